"""test_dips' search (tests/engine/test_dips.py): the paper's point, the 512 seeded initial conditions,
the fine run and the one with eps lowered that single out the lanes whose entering dip is shallow,
and which of those dip between two grid points of a coarse step. Shared with
tests/helpers/oracles.py, which stores the dense references of those lanes."""

from __future__ import annotations

import dataclasses

import numpy as np

import rsjax
from helpers.dense_reference import DIPS_TF, Ref, coarse_step

P = rsjax.params()  # the paper's point (18): eps = 0.05, T = 6
EPS = float(P.eps)
N_ICS, SEED, RADIUS = 512, 0, 1.0  # 512 seeded ICs on the unit sphere: fixed, so the lanes are too
TF = DIPS_TF  # 300 s
FINE_DT = 0.0025  # 2400 steps per period: dips of 0.005 s span two grid points
SHALLOW = 1e-3  # the search looks at entering dips shallower than 0.1% of eps
DELTA = 1e-4  # near_miss_margin of the contract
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


def between_grid_points(ref: Ref, dt: float) -> bool:
    """Whether the first entry is a dip that a run at dt does not see at any grid point: it starts
    and ends inside one step, both of whose grid points have |x^| >= eps."""
    if ref.t_hit is None or ref.t_exit is None:
        return False
    a, b = coarse_step(ref.t_hit, dt)
    return a < ref.t_hit < ref.t_exit < b and ref.norm(a) >= EPS and ref.norm(b) >= EPS


@dataclasses.dataclass
class Search:
    x0: np.ndarray
    fine: object  # Solution at FINE_DT
    refs: dict  # lane -> Ref, for the lanes with a shallow entering dip
    dips: dict  # coarse dt -> dip lanes (sorted)


def search_runs(x0):
    """The fine run (dt 0.0025) and the same with eps lowered by SHALLOW."""
    fine = rsjax.simulate(x0, P, tf=TF, dt=FINE_DT, options=OPTS)
    lowered = rsjax.simulate(x0, P._replace(eps=EPS * (1.0 - SHALLOW)), tf=TF, dt=FINE_DT, options=OPTS)
    return fine, lowered


def shallow(fine, lowered) -> list:
    """The lanes whose entering dip is shallower than SHALLOW: it is not entered with the lowered
    eps, so the hit moves to a later approach, ~T/2 on (a deeper dip is entered a little later, by
    well under 0.1 s)."""
    t, t_low = fine.hitting_time, lowered.hitting_time
    return [int(i) for i in np.flatnonzero(np.isfinite(t) & (t < TF - 1.0) & ~(t_low < t + 1.0))]


def shallow_lanes(x0) -> list:
    """(for tests/helpers/oracles.py: the lanes whose reference is stored)"""
    return shallow(*search_runs(x0))


def dip_lanes(refs: dict) -> dict:
    """coarse dt -> the lanes whose first entry is a dip between two of its grid points."""
    return {dt: sorted(i for i, r in refs.items() if between_grid_points(r, dt)) for dt in COARSE}


def dense_everywhere_lane(refs: dict) -> int:
    """The dip lane that enters first (of any coarse dt): the everywhere-dense check's lane."""
    lanes = {i for v in dip_lanes(refs).values() for i in v}
    return min(lanes, key=lambda i: refs[i].t_hit)
