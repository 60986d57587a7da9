"""rsjax._oracles: the independent reference solvers agree with each other.

The scipy solver uses its own numpy transcription of (1), (13)-(14), (5)-(8); the diffrax solver
uses rsjax.closed_loop(..., switch=False). Their agreement therefore also checks the kernels.
"""

import math

import numpy as np
import pytest

import rsjax
from rsjax import _oracles as R

PAPER_HIT = 137.916  # the hitting time at the paper's point, eq. (18)


@pytest.fixture(scope="module")
def diffrax_paper():
    return R.diffrax_hitting_time(rsjax.PAPER_X0, rsjax.params(), solver="tsit5")


def test_numpy_rhs_matches_closed_loop():
    rng = np.random.default_rng(0)
    f, _jac = R._jitted_rhs_and_jac(rsjax.PAPER)
    for _ in range(50):
        p = rsjax.params(*rng.uniform([0.5, 0.5, 0.5, 3.0, 0.01], [10, 10, 3, 10, 0.1]))
        y = rng.normal(size=5) * rng.uniform(0.1, 3.0)
        k = int(rng.integers(0, 40))
        t = (k + rng.uniform(0.01, 0.99)) * 0.5 * p.T  # strictly inside a half period
        a = R.paper_rhs(t, y, p.k_u, p.k_v, p.M, p.T, first=(k % 2 == 0))
        b = np.asarray(f(t, y, p))
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)


def test_scipy_matches_diffrax_at_paper_point(diffrax_paper):
    t_d, y_d = diffrax_paper
    t_s, y_s = R.scipy_hitting_time(rsjax.PAPER_X0, rsjax.params(), method="LSODA")
    assert t_d is not None and t_s is not None
    assert abs(t_d - PAPER_HIT) < 1e-3
    assert abs(t_s - t_d) < 1e-4
    eps = rsjax.PAPER_VALUES["eps"]
    assert np.linalg.norm(y_s) == pytest.approx(eps, rel=1e-8)
    assert np.linalg.norm(y_d) == pytest.approx(eps, rel=1e-8)
    np.testing.assert_allclose(y_s, y_d, atol=1e-6)


@pytest.mark.parametrize("method", ["RK45", "DOP853", "LSODA", pytest.param("Radau", marks=pytest.mark.slow)])
def test_scipy_methods_agree(method, diffrax_paper):
    t, y = R.scipy_hitting_time(rsjax.PAPER_X0, rsjax.params(), method=method)
    assert t is not None
    assert abs(t - diffrax_paper[0]) < 1e-4


@pytest.mark.slow
def test_kvaerno5_agrees(diffrax_paper):
    t, _ = R.diffrax_hitting_time(rsjax.PAPER_X0, rsjax.params(), solver="kvaerno5")
    assert abs(t - diffrax_paper[0]) < 1e-4


def test_no_event_returns_none_and_state_at_tf():
    p = rsjax.params(eps=1e-9)
    t_d, y_d = R.diffrax_hitting_time(rsjax.PAPER_X0, p, tf=12.0)
    t_s, y_s = R.scipy_hitting_time(rsjax.PAPER_X0, p, tf=12.0, method="DOP853")
    assert t_d is None and t_s is None
    np.testing.assert_allclose(y_s, y_d, atol=1e-8)


def test_inside_ball_at_start():
    x0 = (0.01, 0.0, 0.0, 0.0, 0.0)
    assert R.scipy_hitting_time(x0, rsjax.params())[0] == 0.0
    assert R.diffrax_hitting_time(x0, rsjax.params())[0] == 0.0


def test_bad_arguments():
    with pytest.raises(ValueError, match="method"):
        R.scipy_hitting_time(rsjax.PAPER_X0, rsjax.params(), method="Euler")
    with pytest.raises(ValueError, match="solver"):
        R.diffrax_hitting_time(rsjax.PAPER_X0, rsjax.params(), solver="euler")
    with pytest.raises(ValueError, match="k_u"):
        R.scipy_hitting_time(rsjax.PAPER_X0, rsjax.params(k_u=-1.0))
    with pytest.raises(ValueError, match="x0"):
        R.diffrax_hitting_time((0.0, math.nan, 0, 0, 0), rsjax.params())
