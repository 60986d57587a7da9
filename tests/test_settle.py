"""settle(): T(eps, r) from below, checked against plain simulation of the same samples."""

import numpy as np
import pytest

import rsjax
from rsjax._settle import sample_ics, settle


def test_samples_in_ball_and_on_sphere():
    x = sample_ics(200, 2.0, 3, "mixed")
    n = np.linalg.norm(x, axis=1)
    assert np.allclose(n[:100], 2.0)
    assert np.all(n[100:] <= 2.0 + 1e-12) and n[100:].min() < 1.9
    assert np.array_equal(x, sample_ics(200, 2.0, 3, "mixed"))           # seeded


def test_tiny_budget_against_plain_simulation():
    res = settle(0.05, 1.0, samples=24, seed=1, tf=450.0)
    sol = rsjax.simulate(res.initial_states, rsjax.params(), tf=450.0)
    ht = sol.hitting_time
    assert res.T_estimate == pytest.approx(np.nanmax(ht), abs=1e-12)
    assert np.allclose(res.worst_x0, res.initial_states[np.nanargmax(ht)])
    assert res.not_converged_fraction == pytest.approx(np.mean(~sol.converged))
    # survival curve: P(tau > t) from the same hitting times (non-converged count as > t)
    for t in (50.0, 150.0, 300.0):
        tau = np.where(sol.converged, ht, np.inf)
        assert res.survival(t) == pytest.approx(np.mean(tau > t))
    q = res.quantiles["1.0"]
    assert q["value"] == pytest.approx(np.nanmax(ht)) and q["ci_low"] <= q["value"] <= q["ci_high"]
    d = res.to_dict()
    assert set(d) >= {"T_estimate", "worst_x0", "quantiles", "not_converged_fraction", "samples",
                      "near_miss", "worst_near_miss"}
    assert d["near_miss"] == int(sol.near_miss.sum())
    assert d["worst_near_miss"] == bool(sol.near_miss[np.nanargmax(ht)])
    assert d["tol"] is None and d["dt"] == 0.01         # no tol: the old fixed step


def test_near_miss_count_against_plain_simulation():
    # a margin wide enough to flag some of 24 samples (about 2 delta / 2.3% of them), not all
    delta = 5e-3
    res = settle(0.05, 1.0, samples=24, seed=1, tf=450.0,
                 options=rsjax.Options(records=False, near_miss_margin=delta))
    sol = rsjax.simulate(res.initial_states, rsjax.params(), tf=450.0,
                         options=rsjax.Options(near_miss_margin=delta))
    assert 0 < res.near_miss < 24
    assert res.near_miss == int(sol.near_miss.sum()) == res.to_dict()["near_miss"]
    np.testing.assert_array_equal(res.near_miss_flags, sol.near_miss)
    worst = int(np.nanargmax(sol.hitting_time))
    assert res.worst_near_miss is bool(sol.near_miss[worst])


def test_tol_against_plain_simulation():
    res = settle(0.05, 1.0, samples=8, seed=4, tf=300.0, tol=0.05)
    sol = rsjax.simulate(res.initial_states, rsjax.params(), tf=300.0, tol=0.05,
                         options=rsjax.Options(records=False))
    assert sol.converged.any() and res.T_estimate == float(np.nanmax(sol.hitting_time))
    assert res.near_miss == int(sol.near_miss.sum())
    assert res.worst_near_miss is bool(sol.near_miss[np.nanargmax(sol.hitting_time)])
    d = res.to_dict()
    assert d["tol"] == 0.05 and d["dt"] == sol.config["dt"] and d["dt"] > 0.01
    # the same samples at the fixed step: other bits, a T_estimate within tol of it
    fixed = settle(0.05, 1.0, samples=8, seed=4, tf=300.0)
    assert fixed.T_estimate != res.T_estimate and abs(fixed.T_estimate - res.T_estimate) < 0.05


def test_short_horizon_is_flagged_not_averaged():
    res = settle(0.05, 1.0, samples=16, seed=2, tf=40.0)
    d = res.to_dict()
    assert res.not_converged_fraction > 0.5
    assert "warning" in d
    assert d["quantiles"]["1.0"]["value"] is None          # the worst case lies beyond tf


def test_adversarial_reaches_uniform_maximum():
    res = settle(0.05, 1.0, samples=64, seed=0, tf=600.0, adversarial=True)
    adv = res.adversarial
    assert adv["simulations"] == 64
    # the ES candidate is confirmed by plain simulation
    sol = rsjax.simulate(np.asarray(adv["worst_x0"]), rsjax.params(), tf=600.0)
    assert float(sol.hitting_time) == pytest.approx(adv["T_estimate"], abs=1e-9)
    assert adv["T_estimate"] >= adv["uniform_sphere_max"]
    # the near misses of the search, and of the worst case, whichever found it
    assert adv["worst_near_miss"] is bool(sol.near_miss) and 0 <= adv["near_miss"] <= 64
    if adv["T_estimate"] == res.T_estimate:
        assert res.worst_near_miss is adv["worst_near_miss"]


def test_bad_input():
    with pytest.raises(ValueError, match="eps"):
        settle(-1.0, 1.0, samples=4)
    with pytest.raises(ValueError, match="samples"):
        settle(0.05, 1.0, samples=0)
    for tol in (0.0, -1e-3, float("nan")):
        with pytest.raises(ValueError, match="^tol:"):
            settle(0.05, 1.0, samples=4, tol=tol)
    with pytest.raises(ValueError, match="^dt: give dt or tol"):
        settle(0.05, 1.0, samples=4, dt=0.01, tol=1e-3)
    with pytest.raises(ValueError, match="^tol:"):        # before the Floquet rate is computed
        rsjax.settle_surface([0.05], [1.0], samples=4, tol=0.0)
