"""settle(): T(eps, r) from below, checked against plain simulation of the same samples."""

import dataclasses
from typing import Any

import numpy as np
import pytest

import rsjax
from rsjax._ics import sample_ics
from rsjax._settle import settle

# one compiled engine for every settle and plain simulation here: the same options and, padded,
# the same number of lanes (settle's own default is records=False too)
OPTS = rsjax.Options(records=False)


def test_samples_in_ball_and_on_sphere():
    x = sample_ics(200, 2.0, 3, "mixed")
    n = np.linalg.norm(x, axis=1)
    assert np.allclose(n[:100], 2.0)
    assert np.all(n[100:] <= 2.0 + 1e-12) and n[100:].min() < 1.9
    assert np.array_equal(x, sample_ics(200, 2.0, 3, "mixed"))  # seeded


def test_tiny_budget_against_plain_simulation():
    res = settle(0.05, 1.0, count=24, seed=1, tf=450.0, options=OPTS)
    sol = rsjax.simulate(res.initial_states, rsjax.params(), tf=450.0, options=OPTS)
    ht = sol.hitting_time
    assert res.T_estimate == pytest.approx(np.nanmax(ht), abs=1e-12)
    assert res.worst_x0 is not None and np.allclose(res.worst_x0, res.initial_states[np.nanargmax(ht)])
    assert res.not_converged_fraction == pytest.approx(np.mean(~sol.converged))
    # survival curve: P(tau > t) from the same hitting times (non-converged count as > t)
    for t in (50.0, 150.0, 300.0):
        tau = np.where(sol.converged, ht, np.inf)
        assert res.survival(t) == pytest.approx(np.mean(tau > t))
    # no interval on the maximum: it is a lower bound; the others get order-statistic intervals
    q = res.quantiles["1.0"]
    assert q["value"] == pytest.approx(np.nanmax(ht)) and q["lower_bound"] is True
    assert "ci_low" not in q and "ci_high" not in q
    q5 = res.quantiles["0.5"]
    srt = np.sort(np.where(sol.converged, ht, np.inf))
    assert q5["ci_low"] in srt and q5["ci_high"] in srt and q5["ci_low"] <= q5["value"] <= q5["ci_high"]
    d = res.to_dict()
    surv = d["survival"]
    S, lo, hi = (np.asarray(surv[k]) for k in ("S", "lo", "hi"))
    assert np.all(np.diff(S) <= 0) and np.all(lo <= S) and np.all(S <= hi)
    assert len(surv["t"]) == len(S) and surv["t"][0] == 0.0
    # the exceedance statement counts the 24 draws from the measure
    e = d["exceedance"]
    above = int(np.sum(~sol.converged))
    assert e["samples"] == 24 and e["measure"] == "sphere" and e["draws_above"] == above
    if above == 0:
        assert e["probability"] == 1 - 0.05 ** (1 / 24)
    # the worst case, re-solved by LSODA
    assert d["worst_verified"] is True
    assert abs(d["worst_hitting_time_reference"] - res.T_estimate) < 0.02
    assert set(d) >= {
        "T_estimate",
        "worst_x0",
        "quantiles",
        "not_converged_fraction",
        "samples",
        "near_miss",
        "worst_near_miss",
    }
    assert d["near_miss"] == int(sol.near_miss.sum())
    assert d["worst_near_miss"] == bool(sol.near_miss[np.nanargmax(ht)])
    assert d["tol"] is None and d["dt"] == 0.01  # no tol: the old fixed step


def test_near_miss_count_against_plain_simulation():
    # a margin wide enough to flag some of 24 samples (about 2 delta / 2.3% of them), not all
    delta = 5e-3
    opts = dataclasses.replace(OPTS, near_miss_margin=delta)
    res = settle(0.05, 1.0, count=24, seed=1, tf=450.0, verify=False, options=opts)
    sol = rsjax.simulate(res.initial_states, rsjax.params(), tf=450.0, options=opts)
    assert 0 < res.near_miss < 24
    assert res.near_miss == int(sol.near_miss.sum()) == res.to_dict()["near_miss"]
    np.testing.assert_array_equal(res.near_miss_flags, sol.near_miss)
    worst = int(np.nanargmax(sol.hitting_time))
    assert res.worst_near_miss is bool(sol.near_miss[worst])
    # a near-miss worst case is never reported without saying so
    notes = dataclasses.replace(res, worst_near_miss=True).notes()
    assert any("worst case is a near miss" in n for n in notes)
    assert not any("near miss" in n for n in dataclasses.replace(res, worst_near_miss=False).notes())


def test_tol_against_plain_simulation():
    res = settle(0.05, 1.0, count=8, seed=4, tf=300.0, tol=0.05, verify=False)
    sol = rsjax.simulate(
        res.initial_states, rsjax.params(), tf=300.0, tol=0.05, options=rsjax.Options(records=False)
    )
    assert sol.converged.any() and res.T_estimate == float(np.nanmax(sol.hitting_time))
    assert res.near_miss == int(sol.near_miss.sum())
    assert res.worst_near_miss is bool(sol.near_miss[np.nanargmax(sol.hitting_time)])
    d = res.to_dict()
    assert d["tol"] == 0.05 and d["dt"] == sol.config["dt"] and d["dt"] > 0.01
    # the same samples at the fixed step: other bits, a T_estimate within tol of it
    fixed = settle(0.05, 1.0, count=8, seed=4, tf=300.0, verify=False, options=OPTS)
    assert fixed.T_estimate is not None and res.T_estimate is not None
    assert fixed.T_estimate != res.T_estimate and abs(fixed.T_estimate - res.T_estimate) < 0.05


def test_short_horizon_is_flagged_not_averaged():
    res = settle(0.05, 1.0, count=16, seed=2, tf=40.0, options=OPTS)
    d = res.to_dict()
    assert res.not_converged_fraction > 0.5
    assert "warning" in d
    assert d["quantiles"]["1.0"]["value"] is None  # the worst case lies beyond tf
    # censored at tf: the survival curve ends there above zero, the exceedance counts the misses
    assert d["survival"]["censored"] == int(round(16 * res.not_converged_fraction)) > 0
    assert d["survival"]["S"][-1] == pytest.approx(res.not_converged_fraction + res.failed_fraction)
    e = d["exceedance"]
    assert e["draws_above"] > 0 and e["probability"] > 1 - 0.05 ** (1 / 16)
    assert d["quantiles"]["0.9"]["value"] is None and d["quantiles"]["0.9"]["ci_high"] is None


def test_measure_is_stated_and_chosen():
    res = settle(0.05, 1.0, count=8, seed=3, tf=450.0, measure="sphere", verify=False, options=OPTS)
    assert np.allclose(np.linalg.norm(res.initial_states, axis=1), 1.0)
    d = res.to_dict()
    assert d["measure"] == "sphere" and "sphere" in d["measure_description"]
    assert d["exceedance"]["measure"] == "sphere"


def test_unverified_worst_case_is_said():
    from rsjax._settle import verify_hitting_time

    t, ok = verify_hitting_time(rsjax.PAPER_X0, rsjax.params(), 300.0, 137.91638)
    assert ok and abs(t - 137.91638) < 1e-3
    t2, ok2 = verify_hitting_time(rsjax.PAPER_X0, rsjax.params(), 300.0, 137.91638 + 0.5)
    assert not ok2 and t2 == t


def test_adversarial_reaches_uniform_maximum():
    res = settle(0.05, 1.0, count=64, seed=0, tf=600.0, adversarial=True, options=OPTS)
    adv = res.adversarial
    assert adv is not None and adv["simulations"] == 64
    # the candidates are not draws from the measure: the exceedance counts the 64 draws only
    d = res.to_dict()
    assert d["exceedance"]["samples"] == d["samples"] == 64
    assert d["worst_verified"] is True and abs(d["worst_hitting_time_reference"] - res.T_estimate) < 0.05
    # the ES candidate is confirmed by plain simulation
    sol = rsjax.simulate(np.asarray(adv["worst_x0"]), rsjax.params(), tf=600.0, options=OPTS)
    assert float(sol.hitting_time) == pytest.approx(adv["T_estimate"], abs=1e-9)
    assert adv["T_estimate"] >= adv["uniform_sphere_max"]
    # the near misses of the search, and of the worst case, whichever found it
    assert adv["worst_near_miss"] is bool(sol.near_miss) and 0 <= adv["near_miss"] <= 64
    if adv["T_estimate"] == res.T_estimate:
        assert res.worst_near_miss is adv["worst_near_miss"]


def test_bad_input():
    with pytest.raises(ValueError, match="eps"):
        settle(-1.0, 1.0, count=4)
    kws: tuple[dict[str, Any], ...] = ({"count": 0}, {"samples": 0})
    for kw in kws:  # samples=, the former spelling, is the same check
        with pytest.raises(ValueError, match="^count:"):
            settle(0.05, 1.0, **kw)
    with pytest.raises(ValueError, match="^radius:"):
        settle(0.05, r=-1.0)
    with pytest.raises(TypeError, match="counts"):
        settle(0.05, counts=3)
    for tol in (0.0, -1e-3, float("nan")):
        with pytest.raises(ValueError, match="^tol:"):
            settle(0.05, 1.0, count=4, tol=tol)
    with pytest.raises(ValueError, match="^dt: give dt or tol"):
        settle(0.05, 1.0, count=4, dt=0.01, tol=1e-3)
    with pytest.raises(ValueError, match="^measure:"):
        settle(0.05, 1.0, count=4, measure="cube")
    with pytest.raises(ValueError, match="^confidence:"):
        settle(0.05, 1.0, count=4, confidence=1.0)
    with pytest.raises(ValueError, match="^tol:"):  # before the Floquet rate is computed
        rsjax.settle_surface([0.05], [1.0], count=4, tol=0.0)


def test_settle_keeps_its_batch_and_storing_changes_no_result():
    """Settle.solution is the sampled batch; with store_every it holds the states, so the slowest
    trajectory is read off it (the explorer does), and storing changes none of settle's numbers."""
    p = rsjax.params(k_u=2.5)
    plain = rsjax.settle(0.05, 1.0, count=16, measure="sphere", params=p, verify=False)
    kept = rsjax.settle(
        0.05, 1.0, count=16, measure="sphere", params=p, verify=False,
        options=rsjax.Options(records=False, store_every=50),
    )  # fmt: skip
    np.testing.assert_array_equal(plain.hitting_times, kept.hitting_times)
    assert plain.quantiles == kept.quantiles and plain.T_estimate == kept.T_estimate
    assert plain.solution is not None and kept.solution is not None
    assert plain.solution.states is None and kept.solution.states is not None
    worst = int(np.nanargmax(kept.hitting_times))
    one = kept.solution.with_trajectory(worst)
    assert one.initial_state.tolist() == kept.worst_x0
    assert float(one.hitting_time) == kept.T_estimate


def test_every_sampling_entry_defaults_to_the_one_measure():
    """settle, settle_surface, sample_ics, landscape (and its TOML), the explorer and the CLI sample
    the same measure by default (rsjax._ics.MEASURE), so one point reads the same in each."""
    import inspect

    from rsjax._ics import MEASURE
    from rsjax.cli import build_parser

    assert MEASURE == "sphere"
    for f, name in (
        (rsjax.settle, "measure"),
        (rsjax.settle_surface, "measure"),
        (rsjax.sample_ics, "kind"),
        (rsjax.landscape, "measure"),
    ):
        assert inspect.signature(f).parameters[name].default == MEASURE, f.__name__
    assert rsjax.SweepConfig.from_dict({})["initial_conditions"]["kind"] == MEASURE
    assert build_parser().parse_args(["settle"]).measure == MEASURE
    res = settle(0.05, 1.0, count=8, seed=3, tf=450.0, verify=False, options=OPTS)
    assert res.measure == MEASURE and "measure: uniform on the sphere" in res.summary().lines[1]
    assert np.allclose(np.linalg.norm(res.initial_states, axis=1), 1.0)
    explore = pytest.importorskip("rsjax._explore._app").explore  # last: the extra may be missing
    assert inspect.signature(explore).parameters["measure"].default == MEASURE
