# pyright: basic
"""gradient() and tune() build their programs once per shape: every value a caller changes
(k_u, k_v, M, eps, the initial conditions, the bound, the temperature) is an argument of the
compiled program, not a constant in it, so a second call with new values compiles nothing (the
XLA compilations are counted). The values are checked too: a cached program must still compute
the metric at the new point, not give back the old one."""

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import CompileCounter

import rsjax
from rsjax._ics import sample_ics

X0 = sample_ics(8, 0.3, 0, "sphere")
TF = 300.0  # every one of X0 enters the ball by then at the points below


@functools.cache
def _direct_program(name, T):
    """rsjax.metric built afresh and jitted, once per metric and grid (both modes' tests use it)."""
    return jax.jit(rsjax.metric(name, T=T, tf=TF, dt=0.01))


def _direct(name, p, x0):
    """The metric at ``p`` built afresh (rsjax.metric), for the value a cached program must give."""
    return float(_direct_program(name, float(p.T))(rsjax.Params(*map(jnp.asarray, p)), jnp.asarray(x0)))


@pytest.mark.parametrize("mode", ["reverse", "forward"])
def test_a_second_gradient_with_new_values_compiles_nothing(mode):
    first = rsjax.gradient("mean_hitting_time", rsjax.params(), X0, tf=TF, mode=mode)
    assert first.finite
    p = rsjax.params(k_u=3.3, k_v=4.4, M=1.6, eps=0.06)  # same T: the same grid
    x0 = sample_ics(8, 0.3, 1, "sphere")  # new initial conditions, same shape
    with CompileCounter() as cc:
        second = rsjax.gradient("mean_hitting_time", p, x0, tf=TF, mode=mode)
    assert cc.n == 0, cc.names
    assert second.finite and second.value != first.value
    assert second.value == pytest.approx(_direct("mean_hitting_time", p, x0), rel=1e-12)
    assert second.params["eps"] == 0.06
    # a gradient with its check also reuses the programs of that grid after one build
    rsjax.gradient("mean_hitting_time", p, x0, tf=TF, mode=mode, check=True)
    with CompileCounter() as cc:
        checked = rsjax.gradient("mean_hitting_time", rsjax.params(k_u=2.8), X0, tf=TF, mode=mode, check=True)
    assert cc.n == 0, cc.names
    assert checked.check is not None and checked.check["max_rel_diff_other_mode"] < 1e-6


def test_a_second_tuning_run_with_new_values_compiles_nothing():
    # the grid, verification and bound of tests/test_tune.py's short run (8 ICs, 60 s at dt 0.01,
    # verified to 600 s): in one xdist group with it (conftest.SHARED), the first run here finds its
    # programs built; the second, at new values (the bound among them), must compile nothing
    kw: dict[str, Any] = dict(steps=2, horizon=60.0, dt=0.01, verify_tf=600.0, peak_control_bound="initial")
    rsjax.tune(X0, rsjax.params(), **kw)
    x0 = sample_ics(8, 0.3, 2, "sphere")
    with CompileCounter() as cc:
        res = rsjax.tune(x0, rsjax.params(k_u=3.5, M=1.4), temperature=4.0, **kw)
    assert cc.n == 0, cc.names
    assert res.initial == {"k_u": 3.5, "k_v": 4.0, "M": 1.4, "T": 6.0}
    assert len(res.history) == 3 and np.isfinite([h["loss"] for h in res.history]).all()
    assert res.history[1] != res.history[0]  # it moved from the new start
