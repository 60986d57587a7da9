"""The tracking law (13)-(14) against the error model (11) and the Lyapunov derivative (A1), the
regulator (16)-(17) (switch on |x^|), and x_r(kT) = y_r(kT) = 0 for k = 0, 1, 2, ..."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import SETTINGS, amplitude, direction, gain, period, state5, time
from hypothesis import given
from hypothesis import strategies as st

import rsjax


def paper_ref_by_hand(t, M, T):
    """(u_r, v_r, x_r, y_r) of (5)-(8), extended T-periodically, computed with math only."""
    tau = math.fmod(t, T)
    th = 4.0 * math.pi * tau / T
    pulse = M * math.sin(th)
    integral = (1.0 - math.cos(th)) * M * T / (4.0 * math.pi)
    if tau < T / 2:
        return pulse, 0.0, integral, 0.0
    return 0.0, pulse, 0.0, integral


def _time_derivative(fn, t, s, p, reference):
    """d/dt fn(t, s(t)) along the closed loop (13)-(14): one jvp in (t, s) with tangent (1, s')."""
    s = rsjax.State(*(jnp.asarray(a, dtype=jnp.float64) for a in s))
    sdot = rsjax.closed_loop(t, s, p, reference, switch=False)
    return jax.jvp(lambda tt, ss: fn(tt, ss), (jnp.float64(t), s), (jnp.float64(1.0), sdot))


@jax.jit
def _error_derivative(t, s, p):
    def err(tt, ss):
        ref = rsjax.reference_values(rsjax.PAPER, tt, p.M, p.T)
        return jnp.stack(list(rsjax.tracking_error(ss, ref)))

    return _time_derivative(err, t, s, p, rsjax.PAPER)[1]


@SETTINGS
@given(state5, time, gain, gain, amplitude, period)
def test_error_model_11(s, t, k_u, k_v, M, T):
    p = rsjax.params(k_u=k_u, k_v=k_v, M=M, T=T)
    got = np.asarray(_error_derivative(t, rsjax.State(*s), p))

    x, y, z1, z2, z3 = s
    u_r, v_r, x_r, y_r = paper_ref_by_hand(t, M, T)
    x_e, y_e = x - x_r, y - y_r
    P = z1 + x * z2 + y * z3
    ut = -v_r * P - k_u * x_e  # (13)
    vt = -k_v * (y_e + x * P)  # (14)
    # (11): x~' = (0, 0, v_r, x v_r, y v_r) x_e + e1 u~ + (0, 1, x, x^2, xy) v~
    expected = np.array([ut, vt, v_r * x_e + x * vt, x * v_r * x_e + x * x * vt, y * v_r * x_e + x * y * vt])
    scale = 1.0 + np.abs(expected).max() + abs(v_r * P) + k_v * abs(x * P) * (1 + abs(x) + abs(y))
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-11 * scale)


def _make_lyapunov_derivative(reference):
    @jax.jit
    def vdot(t, s, p):
        def V(tt, ss):
            return rsjax.lyapunov(ss, rsjax.reference_values(reference, tt, p.M, p.T))

        return _time_derivative(V, t, s, p, reference)[1]

    return vdot


_VDOT = {"paper": _make_lyapunov_derivative(rsjax.PAPER), "smooth": _make_lyapunov_derivative(rsjax.SMOOTH)}


@pytest.mark.parametrize("name", ["paper", "smooth"])
@SETTINGS
@given(s=state5, t=time, k_u=gain, k_v=gain, M=amplitude, T=period)
def test_lyapunov_derivative_A1(name, s, t, k_u, k_v, M, T):
    reference = rsjax.PAPER if name == "paper" else rsjax.SMOOTH
    p = rsjax.params(k_u=k_u, k_v=k_v, M=M, T=T)
    got = float(_VDOT[name](t, rsjax.State(*s), p))

    x, y, z1, z2, z3 = s
    if name == "paper":
        _, _, x_r, y_r = paper_ref_by_hand(t, M, T)
    else:
        _, _, x_r, y_r = (float(a) for a in rsjax.reference_values(reference, t, M, T))
    x_e, y_e = x - x_r, y - y_r
    w = y_e + x * (z1 + x * z2 + y * z3)
    expected = -k_u * x_e**2 - k_v * w**2  # (A1)
    assert expected <= 0.0
    # scale: the sizes of the products x~_i x~_i' that sum to V'
    P = z1 + x * z2 + y * z3
    e = np.abs([x_e, y_e, z1, z2, z3])
    f_scale = (
        abs(M) * (1 + abs(P))
        + k_u * abs(x_e)
        + k_v * abs(w) * (1 + abs(x) + x * x + abs(x * y))
        + abs(M) * abs(x_e) * (1 + abs(x) + abs(y))
    )
    scale = 1.0 + e.sum() * f_scale
    assert abs(got - expected) <= 1e-11 * scale, (got, expected)


# --- the regulator (16)-(17) ----------------------------------------------------------------------


def _ref_at(t, M, T):
    return rsjax.reference_values(rsjax.PAPER, t, M, T)


@SETTINGS
@given(direction, st.floats(0.0, 0.999), st.floats(1e-3, 1.0), time, gain, gain)
def test_regulator_is_zero_inside_eps_ball(d, frac, eps, t, k_u, k_v):
    # scale a direction to |x^| = frac * eps < eps
    n = math.sqrt(math.fsum(a * a for a in d))
    s = rsjax.State(*(a / n * frac * eps for a in d))
    assert float(rsjax.norm2(s)) < eps * eps
    u, v = rsjax.regulator(s, _ref_at(t, 1.5, 6.0), k_u, k_v, eps)
    assert float(u) == 0.0 and float(v) == 0.0


@SETTINGS
@given(direction, st.floats(1.0, 100.0), st.floats(1e-3, 1.0), time, gain, gain)
def test_regulator_is_tracking_law_outside_eps_ball(d, factor, eps, t, k_u, k_v):
    n = math.sqrt(math.fsum(a * a for a in d))
    s = rsjax.State(*(a / n * factor * eps * (1 + 1e-9) for a in d))
    assert float(rsjax.norm2(s)) >= eps * eps
    ref = _ref_at(t, 1.5, 6.0)
    u, v = rsjax.regulator(s, ref, k_u, k_v, eps)
    ut, vt = rsjax.tracking_law(s, ref, k_u, k_v)
    assert float(u) == float(ut) and float(v) == float(vt)


@SETTINGS
@given(st.floats(-0.99, 0.99), st.floats(1.0, 10.0), st.integers(1, 4), time, gain, gain)
def test_regulator_switches_on_state_norm_not_on_x(x_frac, big, idx, t, k_u, k_v):
    # |x| < eps but |x^| >= eps: the printed (16) would zero u; (17)'s switch on |x^| keeps both
    # controls on the tracking law, and the hand-written (13)-(14) is what comes out.
    eps = 0.05
    vals = [x_frac * eps, 0.0, 0.0, 0.0, 0.0]
    vals[idx] = big * eps
    s = rsjax.State(*vals)
    M, T = 1.5, 6.0
    u, v = rsjax.regulator(s, _ref_at(t, M, T), k_u, k_v, eps)
    x, y, z1, z2, z3 = vals
    u_r, v_r, x_r, y_r = paper_ref_by_hand(t, M, T)
    P = z1 + x * z2 + y * z3
    u_expected = u_r - v_r * P - k_u * (x - x_r)
    v_expected = v_r - k_v * (y - y_r + x * P)
    np.testing.assert_allclose([float(u), float(v)], [u_expected, v_expected], rtol=1e-9, atol=1e-9)


def test_regulator_switch_concrete():
    ref = rsjax.RefValues(1.0, 0.0, 0.0, 0.0)
    # |x| = 0.01 < eps = 0.05 but |x^| = 1: tracking law, u = u_r - k_u x = 1 - 3 * 0.01
    u, v = rsjax.regulator(rsjax.State(0.01, 0.0, 1.0, 0.0, 0.0), ref, 3.0, 4.0, 0.05)
    assert float(u) == pytest.approx(0.97, abs=1e-15)
    assert float(v) == pytest.approx(-4.0 * 0.01 * 1.0, abs=1e-15)
    # |x^| = 0.04 < eps: both zero
    u, v = rsjax.regulator(rsjax.State(0.0, 0.0, 0.04, 0.0, 0.0), ref, 3.0, 4.0, 0.05)
    assert float(u) == 0.0 and float(v) == 0.0


def test_closed_loop_switch_uses_regulator():
    p = rsjax.params()
    s = rsjax.State(0.0, 0.0, 0.01, 0.0, 0.0)  # inside the eps ball
    t = 1.0
    off = rsjax.closed_loop(t, s, p, switch=True)
    assert all(float(a) == 0.0 for a in off)
    on = rsjax.closed_loop(t, s, p, switch=False)
    # t = T/6 is in the first half period: v_r = 0, u = u_r - k_u (x - x_r) with x = 0
    th = 4 * math.pi * t / 6.0
    u_r, x_r = 1.5 * math.sin(th), 1.5 * 6.0 * (1 - math.cos(th)) / (4 * math.pi)
    assert float(on.x) == pytest.approx(u_r + 3.0 * x_r, rel=1e-13)


# --- x_r(kT) = y_r(kT) = 0 for k = 0, 1, 2, ... (Section III, with k over the non-negative integers)


@SETTINGS
@given(st.integers(0, 1000), amplitude, period)
def test_reference_vanishes_at_multiples_of_T(k, M, T):
    r = rsjax.reference_values(rsjax.PAPER, k * T, M, T)
    tol = 1e-12 * M * T
    assert abs(float(r.x_r)) <= tol and abs(float(r.y_r)) <= tol


def test_reference_vanishes_at_first_multiples_of_T():
    M, T = 1.5, 6.0
    ks = jnp.arange(0, 20, dtype=jnp.float64)
    r = rsjax.reference_values(rsjax.PAPER, ks * T, M, T)
    np.testing.assert_allclose(np.asarray(r.x_r), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(r.y_r), 0.0, atol=1e-12)
    # ... and not in between: x_r(T/4) = MT/(2 pi), y_r(3T/4) = MT/(2 pi)
    assert float(rsjax.reference_values(rsjax.PAPER, T / 4, M, T).x_r) == pytest.approx(M * T / (2 * math.pi))
    assert float(rsjax.reference_values(rsjax.PAPER, 3 * T / 4, M, T).y_r) == pytest.approx(
        M * T / (2 * math.pi)
    )
