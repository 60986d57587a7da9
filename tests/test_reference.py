"""The references: PAPER (5)-(8) and SMOOTH pass check_reference; PAPER against (5)-(8) by hand, its
x_r against a quadrature of u_r, condition (4); custom_reference's refusals and its tabulated
integrals."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import SETTINGS, amplitude, period
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import quad

import rsjax

FOUR_PI = 4.0 * math.pi


def paper_by_hand(t, M, T):
    """(5)-(8) with numpy, extended T-periodically: (u_r, v_r, x_r, y_r)."""
    tau = np.mod(t, T)
    first = tau < T / 2
    pulse = M * np.sin(FOUR_PI * t / T)
    integral = (1.0 - np.cos(FOUR_PI * t / T)) * M * T / FOUR_PI
    return (
        np.where(first, pulse, 0.0),
        np.where(first, 0.0, pulse),
        np.where(first, integral, 0.0),
        np.where(first, 0.0, integral),
    )


@pytest.mark.parametrize("ref", [rsjax.PAPER, rsjax.SMOOTH], ids=lambda r: r.name)
def test_builtin_references_pass_check(ref):
    rsjax.check_reference(ref)  # raises ValueError on failure


@SETTINGS
@given(st.floats(0.0, 5.0), amplitude, period)
def test_paper_matches_5_to_8(periods, M, T):
    t = periods * T
    got = np.array([float(a) for a in rsjax.reference_values(rsjax.PAPER, t, M, T)])
    expected = np.array([float(a) for a in paper_by_hand(t, M, T)])
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-10 * M * max(1.0, T))


def test_paper_matches_5_to_8_on_a_grid():
    M, T = 1.5, 6.0
    t = np.linspace(0.0, 3 * T, 1201)[:-1] + 1e-3  # avoid the exact kinks; 3 periods
    got = np.stack([np.asarray(a) for a in rsjax.reference_values(rsjax.PAPER, jnp.asarray(t), M, T)])
    expected = np.stack(paper_by_hand(t, M, T))
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12)
    # first half: u_r = M sin, v_r = 0; second half: the other way round
    assert np.all(got[1][np.mod(t, T) < T / 2] == 0.0)
    assert np.all(got[0][np.mod(t, T) >= T / 2] == 0.0)


_paper_jit = jax.jit(lambda t, M, T: rsjax.reference_values(rsjax.PAPER, t, M, T))


@settings(max_examples=15, deadline=None)
@given(st.floats(0.0, 3.0), amplitude, period)
def test_paper_x_r_y_r_are_integrals_of_u_r_v_r(periods, M, T):
    # (2): x_r(t) = int_0^t u_r, y_r(t) = int_0^t v_r, by adaptive quadrature of rsjax's u_r, v_r
    t = periods * T
    kinks = [k * T / 2 for k in range(1, 7) if k * T / 2 < t]

    def u(tau):
        return float(_paper_jit(tau, M, T).u_r)

    def v(tau):
        return float(_paper_jit(tau, M, T).v_r)

    r = _paper_jit(t, M, T)
    if t == 0.0:
        assert float(r.x_r) == 0.0 and float(r.y_r) == 0.0
        return
    xq = quad(u, 0.0, t, points=kinks or None, limit=200, epsabs=1e-12, epsrel=1e-12)[0]
    yq = quad(v, 0.0, t, points=kinks or None, limit=200, epsabs=1e-12, epsrel=1e-12)[0]
    assert float(r.x_r) == pytest.approx(xq, abs=1e-9 * M * T)
    assert float(r.y_r) == pytest.approx(yq, abs=1e-9 * M * T)


@SETTINGS
@given(st.floats(0.0, 50.0), amplitude, period)
def test_paper_condition_4(t, M, T):
    r = rsjax.reference_values(rsjax.PAPER, t, M, T)
    assert float(r.x_r) * float(r.v_r) == 0.0


def test_paper_condition_4_dense():
    t = jnp.linspace(0.0, 12.0, 100001)
    r = rsjax.reference_values(rsjax.PAPER, t, 1.5, 6.0)
    assert float(jnp.abs(r.x_r * r.v_r).max()) == 0.0


def test_paper_controls_are_in_S_M():
    # Definition 1 for the paper's pair, by hand on a fine grid: zero mean, reaching +M and -M.
    M, T = 1.5, 6.0
    t = (np.arange(1 << 14) + 0.5) / (1 << 14) * T
    r = rsjax.reference_values(rsjax.PAPER, jnp.asarray(t), M, T)
    for h in (np.asarray(r.u_r), np.asarray(r.v_r)):
        assert abs(h.mean()) < 1e-12
        assert h.max() == pytest.approx(M, rel=1e-6) and h.min() == pytest.approx(-M, rel=1e-6)


# --- custom_reference -----------------------------------------------------------------------------


def paper_u(s):
    return jnp.where(s < 0.5, jnp.sin(FOUR_PI * s), 0.0)


def paper_v(s):
    return jnp.where(s < 0.5, 0.0, jnp.sin(FOUR_PI * s))


def test_custom_paper_pair_is_accepted_and_integrals_tabulated():
    ref = rsjax.custom_reference(paper_u, paper_v, name="paper-again")
    assert isinstance(ref, rsjax.Reference)
    s = jnp.asarray(np.random.default_rng(1).uniform(0.0, 1.0, 4000))
    got = ref.shape(s)
    want = rsjax.PAPER.shape(s)
    for g, w in zip(got, want):
        np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=0, atol=1e-9)
    # the analytic integrals of (7)-(8) at unit M, T, by hand
    s_np = np.asarray(s)
    a = (1.0 - np.cos(FOUR_PI * s_np)) / FOUR_PI
    np.testing.assert_allclose(np.asarray(got[2]), np.where(s_np < 0.5, a, 0.0), atol=1e-9)
    np.testing.assert_allclose(np.asarray(got[3]), np.where(s_np < 0.5, 0.0, a), atol=1e-9)
    # and scaled by M, T through reference_values
    t = jnp.asarray([0.3, 1.7, 4.2, 5.9, 8.8])
    for g, w in zip(
        rsjax.reference_values(ref, t, 1.5, 6.0), rsjax.reference_values(rsjax.PAPER, t, 1.5, 6.0)
    ):
        np.testing.assert_allclose(np.asarray(g), np.asarray(w), atol=1e-8)


def _refused(u, v, *words):
    with pytest.raises(ValueError) as info:
        rsjax.custom_reference(u, v)
    msg = str(info.value)
    for w in words:
        assert w in msg, f"{w!r} not in message {msg!r}"
    return msg


def test_refuses_nonzero_mean():
    # u = 1 - 2 sin^4(pi s): continuous, 1-periodic, reaches +1 (s = 0) and -1 (s = 1/2), mean 1/4
    def u(s):
        return 1.0 - 2.0 * jnp.sin(math.pi * s) ** 4

    _refused(u, paper_v, "u_r", "zero mean")


def test_refuses_amplitude_that_never_reaches_minus_one():
    # positive lobe of height 1 on [0, 1/6), negative lobe of height 1/2 on [1/6, 1/2): zero mean,
    # continuous, periodic, but min = -1/2
    def u(s):
        pos = jnp.sin(6 * math.pi * s)
        neg = -0.5 * jnp.sin(3 * math.pi * (s - 1.0 / 6.0))
        return jnp.where(s < 1.0 / 6.0, pos, jnp.where(s < 0.5, neg, 0.0))

    _refused(u, paper_v, "u_r", "+M and -M")


def test_refuses_square_wave():
    def u(s):  # sign(sin 4 pi s) on [0, 1/2), 0 after: zero mean, +-1, periodic, but jumps
        return jnp.where(s < 0.5, jnp.sign(jnp.sin(FOUR_PI * s)), 0.0)

    _refused(u, paper_v, "u_r", "not continuous")


def test_refuses_pair_violating_condition_4():
    def u(s):
        return jnp.sin(2 * math.pi * s)

    def v(s):
        return jnp.sin(2 * math.pi * s)

    _refused(u, v, "condition (4)")


def test_refuses_non_periodic():
    # cos(3 pi s): zero mean over [0, 1), range [-1, 1], integral sin(3 pi s)/(3 pi) vanishes at 0 and
    # 1, but u(0) = 1 != u(1-) = -1
    def u(s):
        return jnp.cos(3 * math.pi * s)

    _refused(u, paper_v, "u_r", "not periodic")


@pytest.mark.parametrize("which", ["u", "v"])
def test_refuses_non_callable(which):
    args: list = [paper_u, paper_v]
    args[0 if which == "u" else 1] = 1.0
    with pytest.raises(ValueError, match=f"{which}_bar.*callable"):
        rsjax.custom_reference(*args)


def test_refuses_wrong_given_integral():
    def wrong_x(s):  # twice the true integral
        return 2.0 * jnp.where(s < 0.5, (1.0 - jnp.cos(FOUR_PI * s)) / FOUR_PI, 0.0)

    with pytest.raises(ValueError, match=r"x_r is not the integral"):
        rsjax.custom_reference(paper_u, paper_v, wrong_x, None)


def test_check_false_skips_check():
    ref = rsjax.custom_reference(
        lambda s: jnp.sin(2 * math.pi * s), lambda s: jnp.sin(2 * math.pi * s), check=False
    )
    with pytest.raises(ValueError, match="condition"):
        rsjax.check_reference(ref)
