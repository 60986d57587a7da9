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
- with dt (recheck): the lanes whose smallest margin lies within delta + screen (h / T)^p are
  checked against the embedded pair run at a tolerance a hundred times finer than the step (every
  lane, where that bound passes the watched window: the step's error can then hide an approach
  the grid never saw, or take another pass); where the bound is below delta (fine steps) the few
  lanes within it are
  flagged as they are. A lane within the screen reports the pair's answer (the step's, refined)
  where the step vouches for it (the pair's error estimated as a half step's would be), and keeps
  the step's own, flagged, where not; another checked lane keeps the step's answer, flagged where
  the pair does not vouch for it.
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
from .._rosenbrock import ORDER as W_ORDER
from .._steppers import TABLEAUX
from ._adaptive_lane import H_MAX
from ._pairs import PAIRS
from ._result import EngineResult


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
    answer: EngineResult, other: EngineResult, eps, T, delta: float, *, ratio, safety: float, time_tol=None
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
    same = answer.status == other.status
    return same & same_pass & time_ok & (flags_a == flags_o) & ~unsure


def recheck(
    res: EngineResult,
    prm: dict,
    n_p: int,
    method: str,
    options: Options,
    pair_run: Callable[..., EngineResult],
) -> Certified:
    """The fixed step's certificate (see the module's doc). ``pair_run(idx, tol)`` runs the lanes
    ``idx`` on the embedded pair at the hitting-time tolerance tol."""
    order, delta, eps, T = TABLEAUX[method].order, options.near_miss_margin, prm["eps"], prm["T"]
    low = _low_margin(res, eps)
    bound = options.screen * (res.step / T) ** order
    within = (low >= delta) & (low < np.minimum(WINDOW, delta + bound))
    # Where the bound is below delta itself (fine steps: at dt 0.01 it is about delta / 4), the few
    # lanes within it are flagged as they are: a second run would cost the whole horizon's steps to
    # clear a lane or two.
    fine_step = bound < delta
    flagged = within & fine_step
    # refined: the step's answer replaced by the pair's; where the step's error can pass the
    # watched window, every other lane is checked too (the pass that entered, the status), its
    # answer kept
    refine = within & ~fine_step
    check = refine | ((bound >= WINDOW) & ~within)
    sel = np.flatnonzero(check)
    if sel.size == 0:
        return Certified(res.flagged(flagged), check.astype(np.int64), res.steps.copy())
    here, r = res.take(sel), refine[sel]
    # a hundred times finer than the step: far more accurate than the step, and with an error of
    # its own (other steps, another method) that shares nothing with the step's
    other = pair_run(sel, 0.01 * here.step)
    # the pair's error estimated as if it were the step's at half the step (Richardson's quotient,
    # 2^p - 1): it is far smaller, so the estimate errs on the safe side; a kept answer's error is
    # its difference from the pair's
    p_lane = np.where(here.w_used, min(order, W_ORDER), order)
    args = (eps[sel], T[sel], delta)
    safety = options.certificate_safety
    ok = np.where(
        r,
        vouched(other, here, *args, ratio=2.0**p_lane - 1.0, safety=safety),
        vouched(here, other, *args, ratio=1.0, safety=safety),
    )
    flagged[sel] = ~ok
    steps = res.steps.copy()
    steps[sel] += other.steps
    # a refined lane that the pair vouches for reports the pair's answer; one it does not, the
    # step's own, flagged
    take = r & ok
    out = res.with_lanes(sel[take], other.take(take), keep_store=True).flagged(flagged)
    return Certified(out, check.astype(np.int64), steps)


def certify_tol(
    run: Callable[..., EngineResult], prm: dict, tol: float, pair: str, options: Options
) -> Certified:
    """simulate(tol=)'s certificate (see the module's doc). ``run(idx, rtol, hcap)`` runs the lanes
    ``idx`` on the pair at relative tolerances rtol (atol: rtol eps) and longest steps hcap."""
    rho, safety = options.tol_ratio, options.certificate_safety
    order = PAIRS[pair].order
    n, eps, T = len(prm["eps"]), prm["eps"], prm["T"]
    ratio = rho ** min(options.tol_power, order / (order + 1.0)) - 1.0
    rtol = np.full(n, options.tol_kappa * tol)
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
            ratio=ratio, safety=safety, time_tol=tol,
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
