"""The certificate of a hitting time, one mechanism for both steps: an answer is vouched for by a
second run whose error does not share the answer's, and a lane it cannot vouch for is refined or
flagged (EngineResult.unverified, which Solution reports as near_miss).

vouched(): the answer and the second opinion agree on the lane's status and near-miss flags, on
the pass through the ball that entered (their entries less than T/8 apart), and, by
``safety`` times their difference over ``ratio`` (the estimate of the answer's error: the
difference itself where the second opinion is far more accurate, Richardson's quotient where it is
a coarser run of the same method), the hitting time is within ``time_tol`` and no margin lies
within its error of the near-miss margin delta (there the integration cannot say whether that
dip entered).

Its two refinements:
- with dt (recheck): the lanes whose smallest margin lies within delta + screen (h / T)^p (every
  lane, where that bound passes the watched window: the step's error can then hide an approach the
  grid never saw, or take another pass) are refined: certified on the embedded pair as with tol,
  to a tenth of the step, and report that answer, flagged where it cannot be vouched for (a lane
  checked only for the window keeps the step's own answer where the two agree on its status and
  hitting time). Where the bound is below delta (fine steps) the few lanes within it are flagged
  as they are.
- with tol (certify_tol): the answer runs at tol_kappa * tol and the second opinion tol_ratio
  times coarser, in one batch; the lanes not vouched for run again tol_ratio times finer (the fine
  run becoming the coarse one), up to tol_refinements times, then are flagged.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from .._margins import WINDOW, margin_gap, margins, near_miss
from .._options import Options
from .._params import Params
from .._steppers import TABLEAUX
from ._adaptive_lane import H_MAX
from ._pairs import PAIRS
from ._result import EngineResult

# the hitting-time tolerance a lane the fixed step cannot vouch for is certified to, per unit of step
REFINE_TOL = 0.1


class Certified(NamedTuple):
    """A certified run: its result (``unverified`` set), how many times each lane was refined (with
    dt: 1 where it was checked against the pair), and the steps each lane took over every run."""

    result: EngineResult
    refined: np.ndarray
    steps_all: np.ndarray


def _low_margin(res: EngineResult, eps) -> np.ndarray:
    entry, prior = margins(res, eps)
    return np.fmin(np.where(np.isnan(entry), np.inf, entry), prior)


def vouched(
    answer: EngineResult,
    other: EngineResult,
    eps,
    T,
    delta: float,
    *,
    ratio,
    safety: float,
    time_tol=None,
) -> np.ndarray:
    """Where ``other`` vouches for ``answer`` (see the module's doc)."""
    ta, to = answer.hitting_time, other.hitting_time
    with np.errstate(invalid="ignore"):
        # entries through different minima of |x^| (T/2 apart) are never vouched for
        same_pass = np.isnan(ta) | (np.abs(ta - to) < T / 8)
        time_ok = (
            np.ones(answer.n, bool)
            if time_tol is None
            else np.isnan(ta) | (safety * np.abs(ta - to) / ratio <= time_tol)
        )
        low = _low_margin(answer, eps)
        unsure = (low >= delta) & (low < delta + safety * margin_gap(answer, other, eps) / ratio)
    flags_a = near_miss(*margins(answer, eps), delta)
    flags_o = near_miss(*margins(other, eps), delta)
    same = (answer.status == other.status) & (flags_a == flags_o)
    return same & same_pass & time_ok & ~unsure


def recheck(
    res: EngineResult, prm: Params, method: str, options: Options, certified: Callable[..., Certified]
) -> Certified:
    """The fixed step's certificate (see the module's doc). ``certified(idx, tol)`` runs the lanes
    ``idx`` on the embedded pair to the hitting-time tolerances tol, with their certificate."""
    order, delta, eps, T = TABLEAUX[method].order, options.near_miss_margin, prm.eps, prm.T
    low = _low_margin(res, eps)
    bound = options.screen * (res.step / T) ** order
    within = (low >= delta) & (low < np.minimum(WINDOW, delta + bound))
    # Where the bound is below delta itself (fine steps: at dt 0.01 it is about delta / 4), the few
    # lanes within it are flagged as they are: a second run would cost the whole horizon's steps to
    # clear a lane or two.
    fine_step = bound < delta
    # refined: the lanes within reach of the step's error, and, where that error can pass the
    # watched window (an approach the grid never saw, another pass), every lane
    check = (within & ~fine_step) | ((bound >= WINDOW) & ~within)
    sel = np.flatnonzero(check)
    if sel.size == 0:
        return Certified(res.flagged(within & fine_step), check.astype(np.int64), res.steps.copy())
    # a tenth of the step: what a step of RK4 promises of a hitting time at these steps
    tol = REFINE_TOL * res.step[sel]
    better = certified(sel, tol)
    here, cert = res.take(sel), better.result
    # a lane checked only because the step's error could pass the window keeps the step's answer
    # where the certified one agrees with it (its status, its hitting time within tol)
    with np.errstate(invalid="ignore"):
        agree = (here.status == cert.status) & ~(np.abs(here.hitting_time - cert.hitting_time) > tol)
    take = within[sel] | ~agree
    steps = res.steps.copy()
    steps[sel] += better.steps_all
    out = res.with_lanes(sel[take], cert.take(take), keep_store=True)
    flagged = within & fine_step
    flagged[sel] = cert.unverified
    return Certified(out.flagged(flagged), check.astype(np.int64), steps)


def certify_tol(run: Callable[..., EngineResult], prm: Params, tol, pair: str, options: Options) -> Certified:
    """simulate(tol=)'s certificate (see the module's doc). ``run(idx, rtol, hcap)`` runs the lanes
    ``idx`` on the pair at relative tolerances rtol (atol: rtol eps) and longest steps hcap; tol: a
    number, or one per lane."""
    rho, safety = options.tol_ratio, options.certificate_safety
    order = PAIRS[pair].order
    n, eps, T = len(prm.eps), prm.eps, prm.T
    ratio = rho ** min(options.tol_power, order / (order + 1.0)) - 1.0
    rtol = np.broadcast_to(options.tol_kappa * np.asarray(tol, np.float64), (n,)).copy()
    # the longest step follows the tolerance as the pair's own steps do (h ~ tol^(1 / (p + 1))):
    # with one cap for every run, the runs would take the same capped steps where the cap binds,
    # and share those steps' errors, which their difference cannot see
    shrink = rho ** (-1.0 / (order + 1.0))
    hcap = np.full(n, H_MAX * shrink)
    every = np.arange(n)
    # both runs in one batch: the kernel's blocks fill, and the tail of slow lanes is shared
    both = run(
        np.concatenate([every, every]),
        np.concatenate([rtol, rho * rtol]),
        np.concatenate([hcap, hcap / shrink]),
    )
    fine, coarse = both.take(every), both.take(every + n)
    refined, steps = np.zeros(n, np.int64), fine.steps + coarse.steps
    pending, ok = every, np.ones(n, bool)
    for it in range(options.tol_refinements + 1):
        good = vouched(
            fine.take(pending), coarse.take(pending), eps[pending], T[pending], options.near_miss_margin,
            ratio=ratio, safety=safety, time_tol=np.broadcast_to(tol, (n,))[pending],
        )  # fmt: skip
        ok[pending] = good
        bad = pending[~good]
        if bad.size == 0 or it == options.tol_refinements:
            break
        coarse = coarse.with_lanes(bad, fine.take(bad))
        rtol[bad] /= rho
        hcap[bad] *= shrink
        new = run(bad, rtol[bad], hcap[bad])
        steps[bad] += new.steps
        fine = fine.with_lanes(bad, new)
        refined[bad] += 1
        pending = bad
    return Certified(fine.flagged(~ok), refined, steps)
