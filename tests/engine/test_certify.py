"""simulate(tol=): each trajectory's hitting time is within tol of a converged reference, or the
trajectory is flagged near_miss; the step is chosen per trajectory, so splitting a batch changes
nothing; tol and dt are exclusive."""

import json

import helpers
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import rsjax

OPT = rsjax.Options(records=False)


@settings(max_examples=3, deadline=None, derandomize=True)
@given(
    seed=st.integers(0, 10_000), radius=st.floats(0.3, 1.5), k_u=st.floats(2.0, 6.0), k_v=st.floats(1.0, 6.0)
)
def test_tol_honoured_on_random_batches(seed, radius, k_u, k_v):
    x0 = rsjax.sample_ics(16, radius, seed, "sphere")
    p = rsjax.params(k_u=k_u, k_v=k_v)
    tol = 1e-3
    sol = rsjax.simulate(x0, p, tf=400.0, tol=tol, options=OPT)
    ref = rsjax.simulate(x0, p, tf=400.0, dt=0.001, options=OPT)  # 25x finer than tol's step
    assert sol.config["tol"] == tol and sol.config["dt"] > 0.01
    ok = ~sol.near_miss
    assert np.array_equal(sol.status[ok], ref.status[ok])
    both = ok & sol.converged
    assert both.sum() >= 8, "too few converged, unflagged trajectories to compare"
    err = np.abs(sol.hitting_time[both] - ref.hitting_time[both])
    assert np.all(err <= tol), (err.max(), np.flatnonzero(both)[np.argmax(err)])
    assert sol.near_miss.sum() <= 2  # flags stay rare (about 0.4% of lanes on the unit sphere)


def test_tol_against_lsoda_at_the_paper_point(oracle):
    sol = rsjax.simulate(rsjax.PAPER_X0, tol=1e-4)
    t_ref, _ = oracle("paper_lsoda")  # LSODA at rtol 1e-10, to 600 s
    assert not sol.near_miss
    assert abs(sol.hitting_time - t_ref) <= 1e-4
    assert sol.config["dt"] > 0.01


@pytest.mark.parametrize("tol", [1e-6, 1e-7])
def test_entries_next_to_a_half_period_are_within_tol_or_flagged(tol):
    # lanes entering within 0.025 s of a breakpoint kT/2, where a looser tol_kappa (now refused) let
    # the two runs share an error of up to 3.6 tol (tests/data/make_near_break_lanes.py); the
    # references are SciPy's LSODA at rtol 1e-11, half period by half period
    data = json.loads((helpers.DATA / "near_break_lanes.json").read_text())
    x0 = np.array([lane["x0"] for lane in data["lanes"]])
    want = np.array([lane["t_hit"] for lane in data["lanes"]])
    assert np.all(np.abs(want - 3.0 * np.round(want / 3.0)) < 0.025)  # next to kT/2 (T = 6)
    sol = rsjax.simulate(x0, tf=data["tf"], tol=tol, options=OPT)
    ok = ~sol.near_miss
    assert ok.sum() >= 6, "flagging the hard lanes would pass the contract"
    err = np.abs(sol.hitting_time[ok] - want[ok])
    assert np.all(err <= tol), (err.max(), np.flatnonzero(ok)[np.argmax(err)])


def test_steps_do_not_depend_on_the_split():
    x0 = rsjax.sample_ics(16, 1.0, 3, "sphere")
    whole = rsjax.simulate(x0, tf=400.0, tol=1e-3, options=OPT)
    halves = [rsjax.simulate(x0[i : i + 8], tf=400.0, tol=1e-3, options=OPT) for i in (0, 8)]
    assert whole.converged.sum() >= 12
    for name in ("hitting_time", "near_miss", "status"):
        np.testing.assert_array_equal(
            getattr(whole, name), np.concatenate([getattr(h, name) for h in halves])
        )


def test_tol_and_dt_are_exclusive_and_checked():
    with pytest.raises(ValueError, match="dt"):
        rsjax.simulate(rsjax.PAPER_X0, dt=0.01, tol=1e-3)
    with pytest.raises(ValueError, match="tol"):
        rsjax.simulate(rsjax.PAPER_X0, tol=-1.0)
    with pytest.raises(ValueError, match="store_every"):
        rsjax.simulate(rsjax.PAPER_X0, tol=1e-3, options=rsjax.Options(store_every=10))
