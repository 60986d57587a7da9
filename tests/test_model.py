"""System (1), |x^|^2, the tracking error (9) (corrected), the bracket of (12)-(14) (corrected), and
the stiffness estimate of rsjax._model against the closed-loop Jacobian."""

import math

import jax
import jax.numpy as jnp
import numpy as np
from helpers import SETTINGS, gain, scalar, state5
from hypothesis import example, given
from hypothesis import strategies as st

import rsjax
from rsjax._model import stiffness


def ref_values(u_r, v_r, x_r, y_r):
    return rsjax.RefValues(u_r, v_r, x_r, y_r)


@SETTINGS
@given(state5, scalar, scalar)
def test_vector_field_is_system_1(s, u, v):
    x, y, z1, z2, z3 = s
    out = rsjax.vector_field(rsjax.State(*s), u, v)
    expected = (u, v, x * v, x * x * v, x * y * v)  # (1), written out by hand
    np.testing.assert_allclose(np.array(out, dtype=float), np.array(expected), rtol=1e-14, atol=1e-300)


@SETTINGS
@given(state5)
def test_norm2_is_squared_euclidean_norm(s):
    got = float(rsjax.norm2(rsjax.State(*s)))
    np.testing.assert_allclose(got, np.linalg.norm(np.array(s)) ** 2, rtol=1e-13, atol=1e-300)


@SETTINGS
@given(state5, scalar, scalar, scalar, scalar)
def test_tracking_error_subtracts_the_reference(s, u_r, v_r, x_r, y_r):
    # (9) with its erratum: x_e = x - x_r, y_e = y - y_r (the paper prints x - x_e).
    x, y, z1, z2, z3 = s
    e = rsjax.tracking_error(rsjax.State(*s), ref_values(u_r, v_r, x_r, y_r))
    assert isinstance(e, rsjax.State)
    np.testing.assert_array_equal(np.array(e, dtype=float), np.array([x - x_r, y - y_r, z1, z2, z3]))


def test_tracking_error_concrete():
    e = rsjax.tracking_error(rsjax.State(3.0, 5.0, 7.0, 11.0, 13.0), ref_values(0.5, -0.5, 1.0, 2.0))
    assert tuple(float(a) for a in e) == (2.0, 3.0, 7.0, 11.0, 13.0)


@SETTINGS
@given(state5)
def test_bracket_is_z1_plus_x_z2_plus_y_z3(s):
    # (12)-(14) with the erratum: z1 + x z2 + y z3 (the paper's (12) prints z1 + x_2 + y_3).
    x, y, z1, z2, z3 = s
    got = float(rsjax.bracket(rsjax.State(*s)))
    expected = z1 + x * z2 + y * z3
    scale = abs(z1) + abs(x * z2) + abs(y * z3)
    assert abs(got - expected) <= 1e-14 * scale + 1e-300  # atol: subnormal products


def test_bracket_concrete():
    assert float(rsjax.bracket(rsjax.State(2.0, 3.0, 5.0, 7.0, 11.0))) == 5.0 + 14.0 + 33.0


def test_lyapunov_is_half_squared_error():
    s = rsjax.State(1.0, 2.0, 3.0, 4.0, 5.0)
    ref = ref_values(0.0, 0.0, 0.5, -1.0)
    assert float(rsjax.lyapunov(s, ref)) == 0.5 * (0.25 + 9.0 + 9.0 + 16.0 + 25.0)


# --- stiffness estimate against the spectral radius of the closed-loop Jacobian -------------------


@jax.jit
def _jacobian_and_estimate(s, r, k_u, k_v):
    ref = rsjax.RefValues(*r)

    def rhs(sv):
        st_ = rsjax.State(*sv)
        u, v = rsjax.tracking_law(st_, ref, k_u, k_v)
        return jnp.stack(list(rsjax.vector_field(st_, u, v)))

    J = jax.jacfwd(rhs)(s)
    _, v = rsjax.tracking_law(rsjax.State(*s), ref, k_u, k_v)
    return J, stiffness(rsjax.State(*s), ref, k_u, k_v, v)


def _paper_ref(t_frac, M, T):
    """(u_r, v_r, x_r, y_r) of (5)-(8) at t = t_frac * T, by hand."""
    th = 4.0 * math.pi * t_frac
    pulse, integral = M * math.sin(th), (1.0 - math.cos(th)) * M * T / (4.0 * math.pi)
    if t_frac < 0.5:
        return (pulse, 0.0, integral, 0.0)
    return (0.0, pulse, 0.0, integral)


def _check_stiffness(s, r, k_u, k_v):
    J, est = _jacobian_and_estimate(
        jnp.asarray(s, dtype=jnp.float64), jnp.asarray(r, dtype=jnp.float64), k_u, k_v
    )
    rho = float(np.max(np.abs(np.linalg.eigvals(np.asarray(J)))))
    est = float(est)
    assert est >= rho * (1.0 - 1e-10) - 1e-12, (
        f"stiffness estimate {est:.6g} < spectral radius {rho:.6g} at state={s}, ref={r}, "
        f"k_u={k_u}, k_v={k_v}"
    )


@SETTINGS
@given(state5, st.tuples(scalar, scalar, scalar, scalar), gain, gain)
def test_stiffness_bounds_spectral_radius_arbitrary_reference_values(s, r, k_u, k_v):
    _check_stiffness(s, r, k_u, k_v)


@SETTINGS
@given(state5, st.floats(0.0, 1.0, exclude_max=True), st.floats(0.1, 5.0), st.floats(1.0, 30.0), gain, gain)
# Zero state, the paper's reference (5)-(8) with M = 4, T = 6 pi at t = 7T/8 (v_r = -4, y_r = 6),
# k_u = k_v = 0.5: v = v_r + k_v y_r = -1 and the (x, z1) block [[-k_u, -v_r], [v, 0]] of the
# Jacobian has eigenvalues of modulus sqrt(v_r v) = 2, while the estimate is k_v + |v| = 1.5.
@example(s=(0.0, 0.0, 0.0, 0.0, 0.0), t_frac=0.875, M=4.0, T=6.0 * math.pi, k_u=0.5, k_v=0.5)
def test_stiffness_bounds_spectral_radius_paper_reference(s, t_frac, M, T, k_u, k_v):
    _check_stiffness(s, _paper_ref(t_frac, M, T), k_u, k_v)
