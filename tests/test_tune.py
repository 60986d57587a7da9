"""tune(): a short run must lower the worst hitting time that plain simulation measures, on initial
conditions it did not train on, without exceeding the peak-control bound."""

from typing import Any

import numpy as np
import pytest
from helpers import CompileCounter

import rsjax
from rsjax._ics import sample_ics
from rsjax._tune import tune

HELD = sample_ics(8, 1.0, 99, "sphere")
# the training set, its grid (horizon 60 s, dt 0.01) and its verification (600 s) are shared by every
# run below and by its compile-once test at the end (one xdist group, see conftest.SHARED): the
# simulations compile once for them all
TRAIN = sample_ics(8, 1.0, 0, "sphere")


@pytest.fixture(scope="module")
def short_run():
    return tune(
        TRAIN,
        rsjax.params(),
        steps=3,  # 3 steps lower it as far as 6 do here (the same final point, measured)
        learning_rate=0.1,
        horizon=60.0,
        dt=0.01,
        held_out=HELD,
        peak_control_bound="initial",
        verify_tf=600.0,
    )


def test_short_tuning_run_lowers_the_simulated_worst_case_on_held_out_ics(short_run):
    held = HELD
    d = short_run.to_dict()
    assert set(d) >= {
        "initial",
        "final",
        "worst_hitting_time_initial",
        "worst_hitting_time_final",
        "peak_control_initial",
        "peak_control_final",
    }
    assert d["initial"] == {"k_u": 3.0, "k_v": 4.0, "M": 1.5, "T": 6.0}
    assert d["final"] != d["initial"]
    # the verdict is rsjax.simulate's, recomputed here independently
    sol = rsjax.simulate(held, rsjax.Params(**d["final"], eps=0.05), tf=600.0, dt=0.01)
    assert sol.converged.all()
    assert np.max(sol.hitting_time) == pytest.approx(d["held_out"]["worst_hitting_time_final"], abs=1e-9)
    assert d["held_out"]["worst_hitting_time_final"] < d["held_out"]["worst_hitting_time_initial"]
    assert d["worst_hitting_time_final"] < d["worst_hitting_time_initial"]
    # the bound is the paper's own peak control on the training set, and the result respects it
    # (the optimiser's penalty is soft: allow a hair above it)
    assert d["peak_control_bound"] == pytest.approx(d["peak_control_initial"])
    assert d["peak_control_final"] <= 1.01 * d["peak_control_bound"]
    assert len(d["history"]) == 4


def test_path_is_drawn_on_a_landscape(short_run):
    import matplotlib.pyplot as plt
    import xarray as xr

    M, T = np.linspace(1.0, 4.0, 4), np.linspace(3.0, 8.0, 5)
    ds = xr.Dataset(
        {"hitting_time_max": (("k_u", "k_v", "M", "T"), np.arange(20.0).reshape(1, 1, 4, 5))},
        coords={"k_u": [3.0], "k_v": [4.0], "M": M, "T": T},
    )
    fig, ax = plt.subplots(1, 2)
    short_run.plot(ds, ax=ax)
    # the (M, T) axes carry the landscape beneath the path; the (k_u, k_v) axes only the path
    assert len(ax[0].collections) == 1 and len(ax[1].collections) == 0
    assert ax[0].get_xlabel() == "M [rad s-1]" and ax[1].get_ylabel() == "k_v [s-1]"  # UDUNITS
    path = ax[0].lines[0]
    assert np.allclose(path.get_xdata(), [h["M"] for h in short_run.history])
    plt.close(fig)
    with pytest.raises(ValueError, match="landscape"):
        short_run.plot(ds.isel(T=[0]), ax=ax)


def test_a_start_without_a_finite_metric_is_refused():
    from rsjax._gradient import NonFiniteMetric

    # 60 s is too short for the hitting time of these unit-sphere ICs: no loss, no gradient (the
    # training set and grid of short_run: its simulations are compiled already)
    with pytest.raises(NonFiniteMetric, match="not finite at the starting point") as e:
        tune(TRAIN, metric="softmax_hitting_time", horizon=60.0, steps=1, dt=0.01, verify_tf=600.0)
    assert "did not reach the eps-ball" in str(e.value) and "--" not in str(e.value)
    assert f"horizon={e.value.suggestion['horizon']:g} should do" in str(e.value)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"metric": "median_cost"}, "metric"),
        ({"steps": -1}, "steps"),
        ({"learning_rate": 0.0}, "learning_rate"),
        ({"peak_control_bound": "paper"}, "peak_control_bound"),
        ({"bounds": {"k_w": (1, 2)}}, "bounds"),
        ({"bounds": {"M": (2.0, 1.0)}}, "bounds.M"),
        ({"bounds": {"M": (2.0, 3.0)}}, "M"),  # the start M = 1.5 lies outside
        ({"horizon": -5.0}, "horizon"),
        ({"dt": 0.9}, "dt"),  # not small against the smallest T bound, 1
    ],
)
def test_bad_tuning_input_is_refused_before_compiling(kwargs, match):
    x0 = sample_ics(2, 1.0, 0, "sphere")
    with CompileCounter() as cc, pytest.raises(ValueError, match=match):
        tune(x0, **kwargs)
    assert cc.n == 0, f"compiled {cc.names} before refusing"


# tune() builds its loss program once per shape: every value a caller changes (the start, the
# initial conditions, the bound, the temperature) is an argument of it, so a second run with new
# values compiles nothing (the XLA compilations are counted)

X0 = sample_ics(8, 0.3, 0, "sphere")
TF = 300.0  # every one of X0 enters the ball by then at the points below


def test_a_second_tuning_run_with_new_values_compiles_nothing():
    # the grid, verification and bound of the short run above (8 ICs, 60 s at dt 0.01, verified to
    # 600 s): the first run here finds its programs built; the second, at new values (the bound
    # among them), must compile nothing
    kw: dict[str, Any] = dict(steps=2, horizon=60.0, dt=0.01, verify_tf=600.0, peak_control_bound="initial")
    rsjax.tune(X0, rsjax.params(), **kw)
    x0 = sample_ics(8, 0.3, 2, "sphere")
    with CompileCounter() as cc:
        res = rsjax.tune(x0, rsjax.params(k_u=3.5, M=1.4), temperature=4.0, **kw)
    assert cc.n == 0, cc.names
    assert res.initial == {"k_u": 3.5, "k_v": 4.0, "M": 1.4, "T": 6.0}
    assert len(res.history) == 3 and np.isfinite([h["loss"] for h in res.history]).all()
    assert res.history[1] != res.history[0]  # it moved from the new start
