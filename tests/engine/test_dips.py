"""Brief dips into the eps-ball between grid points, and the near-miss flags.

|x^(t)| oscillates with period T/2 and its minima shrink slowly, so the first entry into the ball
|x^| < eps is often a dip just below eps lasting 0.004..0.04 s. A fixed-step engine that tests only
at its grid points misses such a dip when it falls between two grid points and reports a hitting
time about T/2 = 3 s late. rsjax.simulate must find the dip inside the step, and flag a
trajectory ``near_miss`` where the entry is so shallow (``entry_margin`` = 1 - min|x^| of the
entering dip / eps below ``Options.near_miss_margin``), or an earlier approach so close
(``prior_margin`` = min over the earlier local minima of min/eps - 1 below it), that the hitting
time hangs on a hair. The contract
checked here: a hitting time is within accuracy of an independent dense reference, or it is flagged.

What is checked:

- ``search`` finds "dip lanes" among 512 seeded initial conditions on the unit sphere: lanes whose
  first entry (dense reference) is a dip that starts and ends inside one step of the coarse grid
  at dt 0.05 (resp. 0.1), so that |x^| at both grid points of that step is >= eps. It needs no
  engine feature beyond hitting times: a fine run (dt 0.0025) and a second one with eps lowered by
  0.1% single out the lanes whose entering dip is shallower than that (their hitting time jumps by
  about T/2); only those few get the dense reference. At least one dip lane per coarse dt must be
  found, and each is re-verified from scratch with the reference (the dip's start, end and both
  grid points), so nothing here can pass vacuously.
- At dt 0.05 and 0.1 every dip lane gets a hitting time within tolerance of the reference or is
  flagged, and the unflagged ones' margins agree with the reference's minima. At dt 0.05
  (near_miss_margin 1e-4) at least half of them must be unflagged, so flagging everything fails.
  At dt 0.1 RK4's own error exceeds the dip lanes' margins, so they are checked at
  near_miss_margin 2e-3 and may rightly all be flagged (see COARSE, in tests/helpers/dips.py).
- Over all 512 lanes, at dt 0.01 (near_miss_margin 1e-4) and at dt 0.05 and 0.1 (2e-3, above
  RK4's error there), every hitting time is within tolerance of the fine run's or flagged, and at
  least half of the converged lanes are unflagged and accurate; at dt 0.01 the shallow lanes'
  margins match the reference to 2e-5. near_miss follows its definition from the margins.
- A constructed graze: eps set at the first local minimum of |x^| so that the trajectory enters it
  by 1e-6, or misses it by 1e-6; both flagged, and two generous settings (margins of 1.5%) are not.

The reference (``dense_reference``, in tests/helpers/oracles.py: its values are stored in tests/data and
recomputed under --runslow) is scipy's LSODA at rtol 1e-10, atol 1e-12 on the paper's
equations (rsjax._oracles.paper_rhs, an independent numpy transcription), one half period
[kT/2, (k+1)T/2] at a time (the reference (5)-(8) has kinks there). solve_ivp detects events only at
its own step ends, so a dip could hide between them; here every local minimum of |x^|^2 is also
found (a sign change of d|x^|^2/dt between step ends, refined on the dense output), a minimum below
eps counts as an entry, and every half period that comes within 1% of eps is solved again with
max_step = 1e-3. The event is not terminal: the dip's minimum, its exit and the grid point after it
are needed too, so the walk stops once the entering dip has been seen out.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from helpers import oracles
from helpers.dense_reference import Ref, coarse_step
from helpers.dips import (
    COARSE,
    DELTA,
    EPS,
    N_ICS,
    OPTS,
    RADIUS,
    SEED,
    TF,
    P,
    Search,
    dense_everywhere_lane,
    dip_lanes,
    search_runs,
    shallow,
)
from helpers.oracles import GENEROUS, GRAZE_LANE, GRAZE_MARGIN, GRAZE_TF

import rsjax
from rsjax import _engine
from rsjax._oracles import paper_rhs

# the search's point, ICs, steps and tolerances (COARSE): helpers/dips.py
# (dt, delta, tol): every lane of the batch within tol of the fine run, or flagged
BROAD = [(0.01, DELTA, 1e-3), (0.05, 2e-3, 0.05), (0.1, 2e-3, 0.1)]
FINE_CHECK_DT = 0.01  # margins to 2e-5
FINE_CHECK_TOL = 1e-3  # s: RK4 error ~1e-6 eps moves a dip >= 1e-4 deep by < 1e-4 s
FINE_MARGIN_TOL = 2e-5
# An engine may measure only approaches within a few percent of eps (only those can come within
# near_miss_margin of it) and report +inf beyond: accepted where the reference's is above this.
PRIOR_WATCHED = 0.02


# ---- the search ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def search(oracle):
    x0 = rsjax.sample_ics(N_ICS, RADIUS, SEED, "sphere")
    assert np.array_equal(x0, oracles.dips_ics())  # the ICs whose references are stored
    fine, lowered = search_runs(x0)
    # only the few shallow lanes need the dense reference (stored; computed if missing)
    refs = {i: Ref.from_json(oracle("dips_lane", i)) for i in shallow(fine, lowered)}
    return Search(x0, fine, refs, dip_lanes(refs))


@pytest.fixture(scope="module")
def runs(search):
    """Engine runs of the whole batch, one per (dt, near_miss_margin), computed once."""
    cache = {}

    def run(dt, delta=DELTA):
        if (dt, delta) not in cache:
            opts = OPTS if delta == DELTA else dataclasses.replace(OPTS, near_miss_margin=delta)
            cache[dt, delta] = rsjax.simulate(search.x0, P, tf=TF, dt=dt, options=opts)
        return cache[dt, delta]

    return run


def _table(sol, lanes, refs):
    return "\n".join(
        f"lane {i}: t={sol.hitting_time[i]:.6f} ref={refs[i].t_hit:.6f} "
        f"near_miss={bool(sol.near_miss[i])} entry_margin={sol.entry_margin[i]:.3e} "
        f"(ref {refs[i].entry_margin:.3e}) prior_margin={sol.prior_margin[i]:.3e} "
        f"(ref {refs[i].prior_margin:.3e})"
        for i in lanes
    )


def _check_prior(got: float, want: float, tol: float) -> bool:
    if math.isinf(want):
        return math.isinf(got) and got > 0
    return abs(got - want) <= tol or (want > PRIOR_WATCHED and got == math.inf)


# ---- the tests -----------------------------------------------------------------------------------


def test_dip_lanes_found_and_verified(search):
    """Each coarse dt has dip lanes, and the reference shows each is a brief dip between grid
    points; the reference and the fine run agree on every shallow lane's hitting time."""
    for dt in COARSE:
        assert search.dips[dt], f"no dip lane for dt={dt} among {N_ICS} ICs (seed {SEED})"
        for i in search.dips[dt]:
            r = search.refs[i]
            a, b = coarse_step(r.t_hit, dt)
            assert a < r.t_hit < r.dip[0] < r.t_exit < b
            assert r.dip[1] < EPS <= min(r.norm(a), r.norm(b))
            assert r.t_exit - r.t_hit < dt
            # and the walk saw no entry before: every earlier local minimum stays outside the ball
            assert r.prior_margin > 0
    for i, r in search.refs.items():
        assert r.t_hit is not None
        assert abs(search.fine.hitting_time[i] - r.t_hit) < 1e-5, i


def test_reference_dense_everywhere_agrees(search, oracle):
    """The reference's shortcut (LSODA's own steps, <= FAR_STEP, far from eps) loses nothing:
    max_step = 1e-3 on every half period gives the same entry, dip and minima (on the dip lane
    that enters first: ~1 s of LSODA per 100 s of trajectory)."""
    lane = dense_everywhere_lane(search.refs)
    a = search.refs[lane]
    b = Ref.from_json(oracle("dips_lane", lane, "inf"))
    assert a.t_hit is not None and b.t_hit is not None and abs(a.t_hit - b.t_hit) < 1e-6
    assert a.dip is not None and b.dip is not None and abs(a.dip[1] - b.dip[1]) < 1e-9 * EPS
    assert len(a.minima) == len(b.minima)
    np.testing.assert_allclose(np.array(a.minima), np.array(b.minima), rtol=0, atol=1e-6)


@pytest.mark.parametrize("dt", sorted(COARSE))
def test_dip_lanes_at_coarse_dt(search, runs, dt):
    """At dt 0.05 and 0.1 each dip lane (its dip between two grid points) gets its hitting time
    within tolerance of the reference or is flagged near_miss; at dt 0.05 most are not flagged.
    The margins of the unflagged ones agree with the reference's minima."""
    c = COARSE[dt]
    sol = runs(dt, c["delta"])
    lanes = search.dips[dt]
    info = f"dt={dt} near_miss_margin={c['delta']}\n" + _table(sol, lanes, search.refs)
    t_ref = np.array([search.refs[i].t_hit for i in lanes])
    err = np.abs(sol.hitting_time[lanes] - t_ref)  # NaN where not converged
    flagged = np.asarray(sol.near_miss[lanes], dtype=bool)
    accurate = err <= c["tol"]
    assert np.all(flagged | accurate), info
    if c["most_unflagged"]:
        assert 2 * np.sum(~flagged & accurate) >= len(lanes), info
    assert sol.summary()["near_miss"] == int(np.sum(sol.near_miss))
    for i in lanes:
        r = search.refs[i]
        if sol.converged[i] and not sol.near_miss[i]:
            assert abs(sol.entry_margin[i] - r.entry_margin) <= c["margin_tol"], info
            assert _check_prior(sol.prior_margin[i], r.prior_margin, c["margin_tol"]), info


@pytest.mark.parametrize(
    "dt,delta", sorted({(dt, c["delta"]) for dt, c in COARSE.items()} | {(dt, d) for dt, d, _ in BROAD})
)
def test_near_miss_definition(runs, dt, delta):
    """near_miss = (converged and entry_margin < delta) or prior_margin < delta, or the step could
    not vouch for the lane (its margin within reach of the step's error: flagged at a fine step,
    checked against the embedded pair at a coarse one, every lane where the step's error can pass
    the watched window, and flagged there where still unsure; config["refined_unverified"] counts
    those); entry_margin is NaN unless converged; summary() counts the flags."""
    SCREEN = rsjax.Options().screen

    sol = runs(dt, delta)
    conv = sol.converged
    assert np.all(np.isnan(sol.entry_margin[~conv]))
    assert np.all(np.isfinite(sol.entry_margin[conv]))
    assert not np.any(np.isnan(sol.prior_margin))
    near = np.asarray(sol.near_miss, dtype=bool)
    with np.errstate(invalid="ignore"):
        want = (conv & (sol.entry_margin < delta)) | (sol.prior_margin < delta)
        low = np.fmin(np.where(conv, sol.entry_margin, np.inf), sol.prior_margin)
    assert np.all(near[want])
    extra = near & ~want
    # the extra flags are checked lanes: each near the ball, unless every lane was checked
    bound = SCREEN * (sol.config["dt"] / float(sol.params["T"].max())) ** 4
    if bound < _engine.WINDOW:
        assert np.all(low[extra] < 2 * (delta + bound))
    assert extra.sum() <= sol.config["refined_unverified"]
    assert sol.summary()["near_miss"] == int(near.sum())


@pytest.mark.parametrize("dt,delta,tol", BROAD)
def test_contract_on_every_lane(search, runs, dt, delta, tol):
    """Over all 512 lanes: the hitting time is within tol of the fine run's (dt 0.0025, itself
    within 1e-5 s of the reference on every shallow lane), or the lane is flagged (by this run, or
    by the fine run: a graze below 1e-4 has no well-defined answer), the two agree on which lanes
    converge, and at least half of the converged lanes are unflagged and accurate."""
    sol, fine = runs(dt, delta), search.fine
    flagged = np.asarray(sol.near_miss, bool) | np.asarray(fine.near_miss, bool)
    err = np.abs(sol.hitting_time - fine.hitting_time)
    bad = np.flatnonzero((sol.converged | fine.converged) & ~flagged & ~(err <= tol))
    assert bad.size == 0, [
        (
            int(i),
            float(sol.hitting_time[i]),
            float(fine.hitting_time[i]),
            float(sol.entry_margin[i]),
            float(sol.prior_margin[i]),
        )
        for i in bad
    ]
    good = np.sum(fine.converged & ~np.asarray(sol.near_miss, bool) & (err <= tol))
    assert 2 * good >= np.sum(fine.converged), (int(good), int(np.sum(fine.converged)))


def test_margins_match_reference_at_dt_001(search, runs):
    """entry_margin and prior_margin of every shallow lane against the reference's minima."""
    sol = runs(FINE_CHECK_DT)
    lanes = sorted(search.refs)
    info = _table(sol, lanes, search.refs)
    for i in lanes:
        r = search.refs[i]
        assert sol.converged[i], info
        if not sol.near_miss[i]:
            assert abs(sol.hitting_time[i] - r.t_hit) <= FINE_CHECK_TOL, info
        assert abs(sol.entry_margin[i] - r.entry_margin) <= FINE_MARGIN_TOL, info
        assert _check_prior(sol.prior_margin[i], r.prior_margin, FINE_MARGIN_TOL), info
        if min(abs(r.entry_margin - DELTA), abs(r.prior_margin - DELTA)) > FINE_MARGIN_TOL:
            want = r.entry_margin < DELTA or r.prior_margin < DELTA
            assert bool(sol.near_miss[i]) == want, info


# ---- a constructed graze -------------------------------------------------------------------------

# GRAZE_LANE = 1 of the seeded ICs: |x^| falls from 1 to a first minimum 0.819 at 0.31 s; walked to
# GRAZE_TF = 6 s. GRAZE_MARGIN = 1e-6; GENEROUS = 0.015 (> 1e-2, and inside PRIOR_WATCHED: a missed
# approach this close is measured)
GRAZE_DT = 0.01


def test_graze(search, oracle):
    """eps at the first local minimum m1 of |x^|: entering it by 1e-6 (eps = m1 / (1 - 1e-6)) and
    missing it by 1e-6 (eps = m1 / (1 + 1e-6)) are both flagged; entering it by 1.5%
    (eps = m1 / (1 - 0.015)) and missing it by 1.5% (eps = m1 / (1 + 0.015), entering at the next
    minimum instead) are not. The margins agree with the reference's to 2e-5."""
    x0 = search.x0[GRAZE_LANE]
    graze = oracle("dips_graze")  # the walks with these eps (stored)
    probe = Ref.from_json(graze["probe"])  # eps = 1e-3: every minimum walked over
    t1, m1 = probe.minima[0]
    f0 = paper_rhs(0.0, x0, P.k_u, P.k_v, P.M, P.T, True)
    assert x0 @ f0 < 0 and 0 < t1 < 1.0  # |x^| falls from t = 0 straight into its first minimum
    eps = m1 / (1 + np.array([-GRAZE_MARGIN, GRAZE_MARGIN, -GENEROUS, GENEROUS]))
    np.testing.assert_array_equal(eps, graze["eps"])
    refs = [Ref.from_json(r) for r in graze["refs"]]
    # the reference: the first minimum entered by 1e-6 and by 1.5%, missed by 1e-6 and by 1.5%
    np.testing.assert_allclose(
        [refs[0].entry_margin, refs[1].prior_margin, refs[2].entry_margin, refs[3].prior_margin],
        [GRAZE_MARGIN, GRAZE_MARGIN, GENEROUS, GENEROUS],
        rtol=1e-3,
    )
    assert refs[0].t_hit is not None and refs[0].t_exit is not None
    assert refs[0].t_hit < t1 < refs[0].t_exit and refs[0].t_exit - refs[0].t_hit < GRAZE_DT
    a, b = coarse_step(refs[0].t_hit, GRAZE_DT)
    assert min(refs[0].norm(a), refs[0].norm(b)) >= eps[0]  # a graze between grid points
    assert refs[1].t_hit is not None and refs[1].t_hit > 2.0  # missed, entered ~T/2 later
    assert refs[3].t_hit is not None and refs[3].entry_margin > 1e-2

    # (records on: the engine of the other small per-lane-parameter batches)
    sol = rsjax.simulate(
        x0, P._replace(eps=eps), tf=GRAZE_TF, dt=GRAZE_DT, options=dataclasses.replace(OPTS, records=True)
    )
    info = "\n".join(
        f"eps={e:.9f}: status={s} t={t:.6f} (ref {r.t_hit}) near_miss={bool(n)} "
        f"entry_margin={em:.3e} (ref {r.entry_margin if r.dip else None}) "
        f"prior_margin={pm:.3e} (ref {r.prior_margin:.3e})"
        for e, s, t, n, em, pm, r in zip(
            eps, sol.status_names, sol.hitting_time, sol.near_miss, sol.entry_margin, sol.prior_margin, refs
        )
    )
    np.testing.assert_array_equal(np.asarray(sol.near_miss, bool), [True, True, False, False], err_msg=info)
    assert sol.summary()["near_miss"] == 2, info
    # the grazes: where the engine's own trajectory enters or misses the 1e-6 dip is up to its
    # RK4 error (~1e-6 eps); either way the signed margin at the first minimum is 1 - m1/eps
    for n in (0, 1):
        want = 1.0 - m1 / eps[n]
        if sol.converged[n] and abs(sol.hitting_time[n] - t1) < 0.1:
            got = sol.entry_margin[n]  # entered the first minimum
            assert np.isinf(sol.prior_margin[n]), info
        else:
            got = -sol.prior_margin[n]  # missed it: the closest earlier approach
        assert abs(got - want) <= FINE_MARGIN_TOL, info
    # the generous ones: entered (at the first minimum, resp. the next), margins as the reference's
    assert np.all(sol.converged[2:]), info
    for n in (2, 3):
        assert abs(sol.hitting_time[n] - refs[n].t_hit) < 1e-4, info
        assert abs(sol.entry_margin[n] - refs[n].entry_margin) <= FINE_MARGIN_TOL, info
        assert _check_prior(sol.prior_margin[n], refs[n].prior_margin, FINE_MARGIN_TOL), info
    assert np.isinf(sol.prior_margin[2]), info


def test_entry_in_the_last_step_of_a_horizon_ending_mid_chunk(oracle):
    # A dip inside the lane's last step, with the horizon ending inside a chunk: the step before is
    # tested by the step after it, which the lane never takes (found by review). At h = 0.1 from
    # (0.1, 0, 0, 0, 0), |x^| dips to about 0.0887 between t = 0.0 and 0.1, with both grid values
    # outside eps = 0.08875; the hitting time must not depend on the horizon or the chunk.
    x0 = np.array([0.1, 0.0, 0.0, 0.0, 0.0])
    p = rsjax.params(eps=0.08875)
    opts = rsjax.Options(steps_per_period=60)  # (records on: the engine the other 1-lane tests compile)
    short = rsjax.simulate(x0, p, tf=0.09, options=opts)
    long_ = rsjax.simulate(x0, p, tf=3.0, options=opts)
    one = rsjax.simulate(x0, p, tf=0.09, options=dataclasses.replace(opts, chunk=1))
    assert long_.status_names == "converged"
    assert np.sqrt((x0**2).sum()) >= 0.08875  # both grid points of the step are outside
    for sol in (short, one):
        assert sol.status_names == "converged"
        # (at h = 0.1 the certificate refines every lane on the embedded pair, whose steps end on
        # the horizon: the horizons' answers differ by rounding, not by a missed dip)
        assert sol.hitting_time == pytest.approx(float(long_.hitting_time), abs=1e-9)
    t_ref = oracle("dips_last_step_entry")  # DOP853 at rtol 1e-12, max_step 1e-4, to 0.5 s
    assert abs(float(long_.hitting_time) - t_ref) < 2e-3
