"""gradient(): the validated entry point behind `rsjax grad`."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import PAPER_RHO, CompileCounter

import rsjax
from rsjax._gradient import gradient
from rsjax._ics import sample_ics


def test_gradient_checks_itself_against_the_other_mode_and_differences():
    # the Floquet radius compiles in seconds; test_metrics checks tau's derivatives themselves
    g = gradient("spectral_radius", rsjax.params(), check=True, floquet_steps=512)
    assert g.value == pytest.approx(PAPER_RHO, abs=5e-6)
    check = g.check
    assert check is not None
    assert check["max_rel_diff_other_mode"] < 1e-9
    assert check["max_rel_diff_finite_difference"] < 1e-4
    assert all(check["finite_difference"][k] == pytest.approx(g.gradient[k], rel=1e-4) for k in g.gradient)
    d = g.to_dict()
    assert set(d["gradient"]) == {"k_u", "k_v", "M", "T"}
    assert d["config"]["floquet_steps"] == 512 and d["mode"] == "reverse"


def test_batch_forms_and_nan_reasons():
    x = sample_ics(3, 1.0, 0, "sphere")
    g = gradient("max_hitting_time", rsjax.params(), x, tf=60.0, mode="forward")
    # not every trajectory converges in 60 s: no number, and the reason says which and why
    assert np.isnan(g.value)
    d = g.to_dict()
    assert d["value"] is None
    why = str(g.nan_reason)
    assert "did not reach the eps-ball" in why and " of 3 trajectories" in why
    # no value, no gradient: NaN, never the zero a masked NaN differentiates to
    assert all(np.isnan(v) for v in g.gradient.values()) and not g.finite
    assert all(v is None for v in d["gradient"].values())
    # the reason says which horizon would do, and it does
    assert g.suggestion is not None
    tf = g.suggestion["tf"]
    assert tf > 60.0 and f"tf={tf:g} should do" in why and d["suggestion"] == {"tf": tf}
    assert "--" not in why and "--" not in str(g.summary())  # Python speaks Python, not flags
    ok = gradient("max_hitting_time", rsjax.params(), x, tf=tf, mode="forward")
    assert ok.finite and all(np.isfinite(v) and v != 0 for v in ok.gradient.values())


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"name": "speed"}, "metric"),
        ({"name": "cost", "initial_state": np.zeros((2, 5))}, "metric"),  # per trajectory, 2 ICs
        ({"name": "cost", "mode": "sideways"}, "mode"),
        ({"name": "cost", "initial_state": [0, 0, 0, np.nan, 1]}, "initial_state"),
        ({"name": "cost", "initial_state": np.zeros(4)}, "initial_state"),
        ({"name": "cost", "params": rsjax.params(k_u=-1.0)}, "k_u"),
        ({"name": "cost", "params": rsjax.params(T=np.array([5.0, 6.0]))}, "T"),
        ({"name": "cost", "dt": 1.0}, "dt"),
    ],
)
def test_bad_input_names_the_parameter_before_compiling(kwargs, match):
    kwargs = dict(kwargs)
    name = kwargs.pop("name")
    with CompileCounter() as cc, pytest.raises(ValueError, match=match):
        gradient(name, **kwargs)
    assert cc.n == 0, f"compiled {cc.names} before refusing"


# gradient() builds its programs once per shape: every value a caller changes (k_u, k_v, M, eps,
# the initial conditions) is an argument of the compiled program, not a constant in it, so a second
# call with new values compiles nothing (the XLA compilations are counted). The values are checked
# too: a cached program must still compute the metric at the new point, not give back the old one.

X0 = sample_ics(8, 0.3, 0, "sphere")
TF = 300.0  # every one of X0 enters the ball by then at the points below


@functools.cache
def _direct_program(name, T):
    """rsjax.metric built afresh and jitted, once per metric and grid (both modes' tests use it)."""
    return jax.jit(rsjax.metric(name, T=T, tf=TF, dt=0.01))


def _direct(name, p, x0):
    """The metric at ``p`` built afresh (rsjax.metric), for the value a cached program must give;
    in float64, as gradient computes (a metric runs at the precision of its caller's trace)."""
    with jax.enable_x64(True):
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
    assert checked.check is not None  # check=True
    assert checked.check["max_rel_diff_other_mode"] < 1e-6
