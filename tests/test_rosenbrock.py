"""The stiff step of the careful path (rsjax._rosenbrock.w_step, ROS34PW2): its coefficients satisfy
the order conditions, its convergence order fitted against a tight Radau solve is 3, and it stays
stable at a step where RK4 blows up in the large-gain corner."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import oracles

import rsjax
from rsjax import _rosenbrock as W
from rsjax._model import State
from rsjax._reference import PAPER, reference_values
from rsjax._steppers import TABLEAUX, rk_step


def test_order_conditions():
    s = len(W._B)
    al = np.zeros((s, s))
    G = np.diag(np.full(s, W.GAMMA))
    for i in range(s):
        al[i, :i] = W._ALPHA[i]
        G[i, :i] = W._GAMMA[i]
    b = np.asarray(W._B)
    beta = (al + G).sum(axis=1) - W.GAMMA  # beta_i = sum_j (alpha_ij + gamma_ij), j < i
    assert b.sum() == pytest.approx(1.0, abs=1e-14)
    assert b @ (beta + W.GAMMA) == pytest.approx(0.5, abs=1e-14)
    assert b @ al.sum(axis=1) ** 2 == pytest.approx(1 / 3, abs=1e-14)
    assert b @ ((al + G) @ (al + G).sum(axis=1)) == pytest.approx(1 / 6, abs=1e-14)
    # stiffly accurate: the last stage is the solution (b = last row of alpha + gamma)
    np.testing.assert_allclose(b, (al + G)[-1], atol=1e-14)
    np.testing.assert_allclose(W.C_STAGE, al.sum(axis=1), atol=1e-14)


def _run(x0, p, tf, n, method):
    h = tf / n

    def body(i, s):
        t = i * h
        if method == "w":
            refs = [reference_values(PAPER, t + c * h, p.M, p.T) for c in W.C_STAGE]
            return W.w_step(s, refs, p.k_u, p.k_v, h)[0]
        tab = TABLEAUX["rk4"]
        refs = [reference_values(PAPER, t + c * h, p.M, p.T) for c in tab.c]
        return rk_step(tab, s, refs, p.k_u, p.k_v, h)[0]

    return np.array(
        jax.jit(lambda s0: jax.lax.fori_loop(0, n, body, s0))(State(*jnp.asarray(x0, dtype=jnp.float64)))
    )


@pytest.mark.parametrize("case", ["paper", "corner"])
def test_convergence_order_is_three(case, oracle):
    x0, kw, tf = oracles.ROSENBROCK_CASES[case]  # the paper's point over 3 s; the corner over 5 s
    p = rsjax.params(**kw)
    ref = np.asarray(oracle("rosenbrock_radau", case))  # Radau at rtol 1e-12, by half periods
    ns = np.array([300, 600, 1200])
    err = np.array([np.abs(_run(x0, p, tf, n, "w") - ref).max() for n in ns])
    order = -np.polyfit(np.log(ns), np.log(err), 1)[0]
    assert 2.8 < order < 3.4, (err, order)


def test_stable_where_rk4_is_not(oracle):
    # k_u = k_v = 20, M T = 40: at h = 1/30 s RK4 overflows, the W step stays within 0.05 of Radau
    x0, kw, tf = oracles.ROSENBROCK_CASES["corner"]
    assert kw == dict(k_u=20.0, k_v=20.0, M=4.0, T=10.0) and tf == 5.0
    p = rsjax.params(**kw)
    ref = np.asarray(oracle("rosenbrock_radau", "corner"))
    assert not np.all(np.isfinite(_run(x0, p, tf, 150, "rk4")))
    assert np.abs(_run(x0, p, tf, 150, "w") - ref).max() < 0.05
