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
  near_miss_margin 2e-3 and may rightly all be flagged (see COARSE).
- Over all 512 lanes, at dt 0.01 (near_miss_margin 1e-4) and at dt 0.05 and 0.1 (2e-3, above
  RK4's error there), every hitting time is within tolerance of the fine run's or flagged, and at
  least half of the converged lanes are unflagged and accurate; at dt 0.01 the shallow lanes'
  margins match the reference to 2e-5. near_miss follows its definition from the margins.
- A constructed graze: eps set at the first local minimum of |x^| so that the trajectory enters it
  by 1e-6, or misses it by 1e-6; both flagged, and two generous settings (margins of 1.5%) are not.

The reference (``dense_reference``) is scipy's LSODA at rtol 1e-10, atol 1e-12 on the paper's
equations (rsjax._refsolve.paper_rhs, an independent numpy transcription), one half period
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
from scipy.integrate import solve_ivp
from scipy.optimize import brentq, minimize_scalar

import rsjax
from rsjax._params import steps_per_period
from rsjax._refsolve import paper_rhs

P = rsjax.params()                 # the paper's point (18): eps = 0.05, T = 6
EPS = float(P.eps)
N_ICS, SEED, RADIUS = 512, 0, 1.0  # 512 seeded ICs on the unit sphere: fixed, so the lanes are too
TF = 300.0
FINE_DT = 0.0025                   # 2400 steps per period: dips of 0.005 s span two grid points
SHALLOW = 1e-3                     # the search looks at entering dips shallower than 0.1% of eps
DELTA = 1e-4                       # near_miss_margin of the contract
OPTS = rsjax.Options(records=False, near_miss_margin=DELTA)

# Tolerances. What is guarded against is an error of T/2 = 3 s. Below that, the coarse hitting
# time of a shallow dip is limited by RK4 itself, not by how the dip is found: RK4's error in |x^|
# near the entry, measured on these ICs against the reference, is up to 8e-4 eps at dt 0.05 and
# 2e-3 eps at dt 0.1 (it scales like h^4; ~1e-6 eps at dt 0.01). A dip whose depth is of that
# order has its crossing moved by up to its half-width sqrt(2 e eps / |x^|''): 0.03 s at dt 0.05
# (lane 39, a natural graze 8e-6 eps deep that RK4 enters 8e-4 eps deeper, comes out 0.032 s
# early) and ~0.06 s at dt 0.1. Hence 0.05 s and 0.1 s, still 60x and 30x below T/2. The margins
# carry the same errors in eps units: 2e-3 and 5e-3. How the engine looks between grid points
# must not be coarser than RK4 itself: a cubic Hermite of |x^|^2 through a step's end values and
# slopes, even on exact states, is off by up to 3e-3 eps at dt 0.1 on a step that starts at a
# kink (5e-5 at dt 0.05), enough to enter an approach that stays outside, T/2 early.
#
# near_miss_margin. The contract can only hold where delta exceeds the integrator's own error:
# where RK4's trajectory is off by more than delta, it may enter a dip the exact solution misses
# (or miss one it enters) by more than delta, unflagged and T/2 off, however well the dip is found.
# Calibration on this sample with an ideal detector (the RK4 solution itself evaluated between
# grid points, by one RK4 step of size s from the step start, against the exact first entry):
# at dt 0.1 it breaks the contract on 4 lanes at delta = 1e-4 (93, 124, 264: RK4 misses the dip,
# 3 s late; 488: RK4 enters an approach the exact solution misses, 3 s early) and on none at
# 1e-3 or more; at dt 0.05 on none, but lane 124 holds only by 5% (RK4 misses its 1.8e-4 dip by
# 0.95e-4, just flagged). Hence:
# - the dip lanes at dt 0.05 are checked at delta = 1e-4: their RK4 error (1e-5..4e-5 eps, lane 39
#   aside, which RK4 enters deeper) is far below their margins (2.6e-4..6e-4), and most must come
#   out unflagged;
# - at dt 0.1 RK4's error on the same lanes (2e-4..6e-4 eps) is above their margins, so they are
#   checked at delta = 2e-3, where an ideal engine may rightly flag them all; that it does not flag
#   everything is checked over the whole batch (test_contract_on_every_lane);
# - over the whole batch, delta = 2e-3 at dt 0.05 and 0.1 (above the worst RK4 error seen, 2e-3
#   eps, and clear of lane 124), 1e-4 at dt 0.01.
COARSE = {
    0.05: dict(delta=DELTA, tol=0.05, margin_tol=2e-3, most_unflagged=True),
    0.1: dict(delta=2e-3, tol=0.1, margin_tol=5e-3, most_unflagged=False),
}
# (dt, delta, tol): every lane of the batch within tol of the fine run, or flagged
BROAD = [(0.01, DELTA, 1e-3), (0.05, 2e-3, 0.05), (0.1, 2e-3, 0.1)]
FINE_CHECK_DT = 0.01      # margins to 2e-5
FINE_CHECK_TOL = 1e-3     # s: RK4 error ~1e-6 eps moves a dip >= 1e-4 deep by < 1e-4 s
FINE_MARGIN_TOL = 2e-5
# An engine may measure only approaches within a few percent of eps (only those can come within
# near_miss_margin of it) and report +inf beyond: accepted where the reference's is above this.
PRIOR_WATCHED = 0.02


# ---- the dense reference -------------------------------------------------------------------------

RTOL, ATOL = 1e-10, 1e-12
FAR_STEP = 0.02      # LSODA's own steps are <= 0.022 s here: no two extrema of |x^| fit in one
NEAR_STEP = 1e-3     # max_step where |x^| comes within NEAR of eps
NEAR = 1e-2


@dataclasses.dataclass
class Ref:
    """One trajectory of the tracking closed loop (1) + (13)-(14), walked up to its first entry
    into the ball and the end of the entering dip."""

    eps: float
    t_hit: float | None            # first instant with |x^| = eps, downwards (None: not by tf)
    minima: list                   # (t, |x^|) of every interior local minimum walked over
    segs: list                     # (t0, t1, dense output) per half period
    dip: tuple | None = None       # (t, |x^|): the entering dip's minimum
    t_exit: float | None = None    # where that dip leaves the ball again

    def norm(self, t: float) -> float:
        for a, b, s in self.segs:
            if a - 1e-12 <= t <= b + 1e-12:
                return float(np.linalg.norm(s(t)))
        raise ValueError(f"t={t} was not integrated")

    @property
    def prior(self) -> list:
        return [m for t, m in self.minima if self.t_hit is None or t < self.t_hit]

    @property
    def entry_margin(self) -> float:
        return 1.0 - self.dip[1] / self.eps

    @property
    def prior_margin(self) -> float:
        return min(self.prior) / self.eps - 1.0 if self.prior else math.inf


def _half_period(y0, t0, t1, p, first: bool, max_step: float, events: bool):
    eps2 = p.eps * p.eps

    def rhs(t, y):
        return paper_rhs(t, y, p.k_u, p.k_v, p.M, p.T, first)

    def event(t, y):
        return float(y @ y) - eps2

    event.direction = -1
    s = solve_ivp(rhs, (t0, t1), y0, method="LSODA", rtol=RTOL, atol=ATOL, max_step=max_step,
                  dense_output=True, events=event if events else None)
    if s.status != 0:
        raise RuntimeError(f"LSODA failed at t={s.t[-1]:.6g}: {s.message}")
    ts, ys = s.t, s.y.T
    g = np.einsum("ij,ij->i", ys, ys) - eps2
    dg = np.array([2.0 * (y @ rhs(t, y)) for t, y in zip(ts, ys)])

    def n2(t):
        y = s.sol(t)
        return float(y @ y)

    mins = []
    for i in np.flatnonzero((dg[:-1] < 0) & (dg[1:] >= 0)):
        r = minimize_scalar(n2, bounds=(ts[i], ts[i + 1]), method="bounded",
                            options=dict(xatol=1e-13))
        mins.append((float(r.x), math.sqrt(r.fun)))
    return s, ts, g, mins


def dense_reference(x0, p, tf: float, near: float = NEAR) -> Ref:
    """Walk the half periods of [0, tf] to the first entry into the ball and the end of its dip.

    ``near``: half periods whose |x^| comes within this relative distance of eps are solved with
    max_step = NEAR_STEP (``near=inf``: all of them)."""
    p = rsjax.Params(*(float(v) for v in p))
    eps = p.eps
    y = np.asarray(x0, dtype=np.float64)
    half = 0.5 * p.T
    ref = Ref(eps, None, [], [])
    k = 0
    while k * half < tf - 1e-12:
        t0, t1 = k * half, min((k + 1) * half, tf)
        first = k % 2 == 0
        # a first pass on LSODA's own steps; where |x^| (at a step end or a local minimum) comes
        # within `near` of eps, the half period is solved again with max_step and the event
        s, ts, g, mins = _half_period(y, t0, t1, p, first, FAR_STEP, events=False)
        lowest = min([m for _, m in mins] + [math.sqrt(max(v + eps * eps, 0.0)) for v in g])
        if lowest < eps * (1.0 + near):
            s, ts, g, mins = _half_period(y, t0, t1, p, first, NEAR_STEP, events=True)
        ref.segs.append((t0, t1, s.sol))
        ref.minima += mins

        def gf(t, _s=s):
            v = _s.sol(t)
            return float(v @ v) - eps * eps

        if ref.t_hit is None:
            cand = list(s.t_events[0][:1]) if s.t_events else []   # seen at the step ends
            for tm, m in mins:                      # a dip that starts and ends inside one step
                if m < eps:
                    j = int(np.searchsorted(ts, tm)) - 1
                    if g[j] > 0:
                        cand.append(brentq(gf, ts[j], tm, xtol=1e-14))
                    break
            if cand:
                ref.t_hit = float(min(cand))
        if ref.t_hit is not None and ref.dip is None:
            after = [mm for mm in mins if mm[0] > ref.t_hit]
            if after:
                ref.dip = after[0]
        if ref.dip is not None and ref.t_exit is None and ref.dip[1] < eps:
            up = [j for j in np.flatnonzero(ts > ref.dip[0]) if g[j] > 0]
            if up:      # (the dip's minimum may lie in the previous half period)
                ref.t_exit = brentq(gf, max(ref.dip[0], t0), ts[up[0]], xtol=1e-14)
        y = s.y[:, -1]
        k += 1
        if ref.t_exit is not None:
            break
    return ref


def coarse_step(t: float, dt: float, T: float = float(P.T)) -> tuple[float, float]:
    """The grid step [k h, (k+1) h] of a run at dt that contains t (h = T / n_p, as simulate)."""
    h = T / steps_per_period(T, dt)
    k = math.floor(t / h)
    return k * h, (k + 1) * h


def between_grid_points(ref: Ref, dt: float) -> bool:
    """Whether the first entry is a dip that a run at dt does not see at any grid point: it starts
    and ends inside one step, both of whose grid points have |x^| >= eps."""
    if ref.t_hit is None or ref.t_exit is None:
        return False
    a, b = coarse_step(ref.t_hit, dt)
    return a < ref.t_hit < ref.t_exit < b and ref.norm(a) >= EPS and ref.norm(b) >= EPS


# ---- the search ----------------------------------------------------------------------------------

@dataclasses.dataclass
class Search:
    x0: np.ndarray
    fine: object          # Solution at FINE_DT
    refs: dict            # lane -> Ref, for the lanes with a shallow entering dip
    dips: dict            # coarse dt -> dip lanes (sorted)


@pytest.fixture(scope="module")
def search():
    x0 = rsjax.sample_ics(N_ICS, RADIUS, SEED, "sphere")
    fine = rsjax.simulate(x0, P, tf=TF, dt=FINE_DT, options=OPTS)
    lowered = rsjax.simulate(x0, P._replace(eps=EPS * (1.0 - SHALLOW)), tf=TF, dt=FINE_DT,
                             options=OPTS)
    t, t_low = fine.hitting_time, lowered.hitting_time
    # an entering dip shallower than SHALLOW is not entered with the lowered eps: the hit moves to a
    # later approach, ~T/2 on (a deeper dip is entered a little later, by well under 0.1 s)
    shallow = np.flatnonzero(np.isfinite(t) & (t < TF - 1.0) & ~(t_low < t + 1.0))
    refs = {int(i): dense_reference(x0[i], P, TF) for i in shallow}
    dips = {dt: sorted(i for i, r in refs.items() if between_grid_points(r, dt)) for dt in COARSE}
    return Search(x0, fine, refs, dips)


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
        f"(ref {refs[i].prior_margin:.3e})" for i in lanes)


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


def test_reference_dense_everywhere_agrees(search):
    """The reference's shortcut (LSODA's own steps, <= FAR_STEP, far from eps) loses nothing:
    max_step = 1e-3 on every half period gives the same entry, dip and minima (on the dip lane
    that enters first: ~1 s of LSODA per 100 s of trajectory)."""
    lanes = sorted({i for v in search.dips.values() for i in v}, key=lambda i: search.refs[i].t_hit)
    a = search.refs[lanes[0]]
    b = dense_reference(search.x0[lanes[0]], P, TF, near=math.inf)
    assert a.t_hit is not None and abs(a.t_hit - b.t_hit) < 1e-6
    assert abs(a.dip[1] - b.dip[1]) < 1e-9 * EPS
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
    err = np.abs(sol.hitting_time[lanes] - t_ref)          # NaN where not converged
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


@pytest.mark.parametrize("dt,delta", sorted({(dt, c["delta"]) for dt, c in COARSE.items()}
                                            | {(dt, d) for dt, d, _ in BROAD}))
def test_near_miss_definition(runs, dt, delta):
    """near_miss = (converged and entry_margin < delta) or prior_margin < delta; entry_margin is
    NaN unless converged; summary() counts the flags."""
    sol = runs(dt, delta)
    conv = sol.converged
    assert np.all(np.isnan(sol.entry_margin[~conv]))
    assert np.all(np.isfinite(sol.entry_margin[conv]))
    assert not np.any(np.isnan(sol.prior_margin))
    with np.errstate(invalid="ignore"):
        want = (conv & (sol.entry_margin < delta)) | (sol.prior_margin < delta)
    np.testing.assert_array_equal(np.asarray(sol.near_miss, dtype=bool), want)
    assert sol.summary()["near_miss"] == int(want.sum())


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
    assert bad.size == 0, [(int(i), float(sol.hitting_time[i]), float(fine.hitting_time[i]),
                            float(sol.entry_margin[i]), float(sol.prior_margin[i])) for i in bad]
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

GRAZE_LANE = 1        # of the seeded ICs: |x^| falls from 1 to a first minimum 0.819 at 0.31 s
GRAZE_TF = 6.0
GRAZE_DT = 0.01
GRAZE_MARGIN = 1e-6
GENEROUS = 0.015      # > 1e-2, and inside PRIOR_WATCHED: a missed approach this close is measured


def test_graze(search):
    """eps at the first local minimum m1 of |x^|: entering it by 1e-6 (eps = m1 / (1 - 1e-6)) and
    missing it by 1e-6 (eps = m1 / (1 + 1e-6)) are both flagged; entering it by 1.5%
    (eps = m1 / (1 - 0.015)) and missing it by 1.5% (eps = m1 / (1 + 0.015), entering at the next
    minimum instead) are not. The margins agree with the reference's to 2e-5."""
    x0 = search.x0[GRAZE_LANE]
    probe = dense_reference(x0, P._replace(eps=1e-3), GRAZE_TF)
    t1, m1 = probe.minima[0]
    f0 = paper_rhs(0.0, x0, P.k_u, P.k_v, P.M, P.T, True)
    assert x0 @ f0 < 0 and 0 < t1 < 1.0     # |x^| falls from t = 0 straight into its first minimum
    eps = m1 / (1 + np.array([-GRAZE_MARGIN, GRAZE_MARGIN, -GENEROUS, GENEROUS]))
    refs = [dense_reference(x0, P._replace(eps=e), GRAZE_TF) for e in eps]
    # the reference: the first minimum entered by 1e-6 and by 1.5%, missed by 1e-6 and by 1.5%
    np.testing.assert_allclose([refs[0].entry_margin, refs[1].prior_margin, refs[2].entry_margin,
                                refs[3].prior_margin],
                               [GRAZE_MARGIN, GRAZE_MARGIN, GENEROUS, GENEROUS], rtol=1e-3)
    assert refs[0].t_hit < t1 < refs[0].t_exit and refs[0].t_exit - refs[0].t_hit < GRAZE_DT
    a, b = coarse_step(refs[0].t_hit, GRAZE_DT)
    assert min(refs[0].norm(a), refs[0].norm(b)) >= eps[0]      # a graze between grid points
    assert refs[1].t_hit is not None and refs[1].t_hit > 2.0    # missed, entered ~T/2 later
    assert refs[3].t_hit is not None and refs[3].entry_margin > 1e-2

    sol = rsjax.simulate(x0, P._replace(eps=eps), tf=GRAZE_TF, dt=GRAZE_DT, options=OPTS)
    info = "\n".join(f"eps={e:.9f}: status={s} t={t:.6f} (ref {r.t_hit}) near_miss={bool(n)} "
                     f"entry_margin={em:.3e} (ref {r.entry_margin if r.dip else None}) "
                     f"prior_margin={pm:.3e} (ref {r.prior_margin:.3e})"
                     for e, s, t, n, em, pm, r in zip(eps, sol.status_names, sol.hitting_time,
                                                      sol.near_miss, sol.entry_margin,
                                                      sol.prior_margin, refs))
    np.testing.assert_array_equal(np.asarray(sol.near_miss, bool), [True, True, False, False],
                                  err_msg=info)
    assert sol.summary()["near_miss"] == 2, info
    # the grazes: where the engine's own trajectory enters or misses the 1e-6 dip is up to its
    # RK4 error (~1e-6 eps); either way the signed margin at the first minimum is 1 - m1/eps
    for n in (0, 1):
        want = 1.0 - m1 / eps[n]
        if sol.converged[n] and abs(sol.hitting_time[n] - t1) < 0.1:
            got = sol.entry_margin[n]                   # entered the first minimum
            assert np.isinf(sol.prior_margin[n]), info
        else:
            got = -sol.prior_margin[n]                  # missed it: the closest earlier approach
        assert abs(got - want) <= FINE_MARGIN_TOL, info
    # the generous ones: entered (at the first minimum, resp. the next), margins as the reference's
    assert np.all(sol.converged[2:]), info
    for n in (2, 3):
        assert abs(sol.hitting_time[n] - refs[n].t_hit) < 1e-4, info
        assert abs(sol.entry_margin[n] - refs[n].entry_margin) <= FINE_MARGIN_TOL, info
        assert _check_prior(sol.prior_margin[n], refs[n].prior_margin, FINE_MARGIN_TOL), info
    assert np.isinf(sol.prior_margin[2]), info


def test_entry_in_the_last_step_of_a_horizon_ending_mid_chunk():
    # A dip inside the lane's last step, with the horizon ending inside a chunk: the step before is
    # tested by the step after it, which the lane never takes (found by review). At h = 0.1 from
    # (0.1, 0, 0, 0, 0), |x^| dips to about 0.0887 between t = 0.0 and 0.1, with both grid values
    # outside eps = 0.08875; the hitting time must not depend on the horizon or the chunk.
    x0 = np.array([0.1, 0.0, 0.0, 0.0, 0.0])
    p = rsjax.params(eps=0.08875)
    opt = dict(steps_per_period=60, records=False)
    short = rsjax.simulate(x0, p, tf=0.09, options=rsjax.Options(**opt))
    long_ = rsjax.simulate(x0, p, tf=3.0, options=rsjax.Options(**opt))
    one = rsjax.simulate(x0, p, tf=0.09, options=rsjax.Options(chunk=1, **opt))
    assert long_.status_names == "converged"
    assert np.sqrt((x0 ** 2).sum()) >= 0.08875       # both grid points of the step are outside
    for sol in (short, one):
        assert sol.status_names == "converged"
        assert sol.hitting_time == pytest.approx(float(long_.hitting_time), abs=1e-12)
    t_ref = _dense_first_entry(x0, p, 0.5)
    assert abs(float(long_.hitting_time) - t_ref) < 2e-3


def _dense_first_entry(x0, p, tf):
    """First t with |x^(t)| < eps by DOP853 at rtol 1e-12 with max_step 1e-4 (no dip hides)."""
    def rhs(t, y):
        return paper_rhs(t, y, float(p.k_u), float(p.k_v), float(p.M), float(p.T), True)

    def ev(t, y):
        return float(y @ y) - float(p.eps) ** 2

    ev.terminal, ev.direction = True, -1
    sol = solve_ivp(rhs, (0.0, tf), x0, method="DOP853", rtol=1e-12, atol=1e-14, max_step=1e-4, events=ev)
    return float(sol.t_events[0][0])
