# pyright: basic
"""simulate(tol=): the adaptive path (rsjax._engine._adaptive) run at two tolerances, the finer one's
answer reported and the pair of runs used as its certificate.

Every trajectory is integrated with its own adaptive steps at the relative tolerance KAPPA * tol
(the "fine" run, whose answer is reported) and at RHO times that (the "coarse" run). The two runs
take different steps (their longest step follows the tolerance too), so they do not share a blind
spot the way a fixed step and its half do. The global error is taken to fall at least as the
tolerance to the power P_EFF (tolerance proportionality promises p / (p + 1) for a pair of order
p; P_EFF is the smaller), so |fine - coarse| / (RHO^P_EFF - 1) estimates the fine run's error: of
the hitting time, and of the margins by which each approach of the ball stayed out and the entering
dip went in. A trajectory is vouched for where the two runs agree on its status and near-miss
flags, SAFETY times the estimate of its hitting time's error is within tol, and no margin is
within SAFETY times its estimated error of the near-miss margin delta (there the pass that
entered is not decided by the integration). The others are refined: the fine run becomes the
coarse one and the lane is run again at a tolerance RHO times finer, up to MAX_REFINE times; a
lane still not vouched for then is flagged (``unverified``, which Solution reports as near_miss).
"""

from __future__ import annotations

import numpy as np

from .._margins import margin_gap, margins, near_miss
from .._status import Status
from . import _adaptive
from ._adaptive_lane import H_MAX
from ._pairs import PAIRS

# the fine run's relative tolerance per second of tol (rtol = KAPPA * tol), and its absolute
# tolerance in units of eps times that (the state is of the size of eps where hitting times are
# decided); measured on the paper's case (docs/performance.md): the fine run's hitting time error
# is then about tol / 10, so few lanes need a refinement
KAPPA = 3e-3
RHO = 10.0
# the pair: Dormand and Prince's 8(5,3) takes 3 to 5 times less work than their 5(4) for the
# same certified answer at tol 1e-3 and 1e-6 (rsjax bench: rsjax-tol-1e-3 and -1e-6 both ways)
PAIR = "dop853"
SAFETY = 2.0
# the power of the tolerance that the global error is assumed to follow at least. Tolerance
# proportionality promises p / (p + 1), but on the lanes whose error is decided near eps (a
# shallow entry) the runs here fell short of it (DOP853 at tol 1e-6: an unflagged hitting time
# 3.8 tol off with p / (p + 1)); 1/2 takes a tenfold tighter tolerance to cut the error 3.2 times
P_EFF = 0.5
MAX_REFINE = 4


def _time(raw):
    t = np.where(raw["hit_k"] >= 0, raw["tau_hit"], 0.0)
    return np.where(raw["status"] == Status.CONVERGED, t, np.nan)


def vouched(fine: dict, coarse: dict, eps, T, tol: float, delta: float, order: int) -> np.ndarray:
    """Where the fine run's answer is vouched for by the pair of runs (see the module's doc)."""
    r = RHO ** min(P_EFF, order / (order + 1.0)) - 1.0
    tf_, tc_ = _time(fine), _time(coarse)
    with np.errstate(invalid="ignore"):
        dt_err = SAFETY * np.abs(tf_ - tc_) / r
        time_ok = np.isnan(tf_) | (dt_err <= tol)
        # entries through different minima of |x^| (T/2 apart) are never vouched for
        time_ok &= np.isnan(tf_) | (np.abs(tf_ - tc_) < T / 8)
    same = fine["status"] == coarse["status"]
    flags_f = near_miss(*margins(fine, eps), delta)
    flags_c = near_miss(*margins(coarse, eps), delta)
    ef, pf = margins(fine, eps)
    low = np.fmin(np.where(np.isnan(ef), np.inf, ef), pf)
    with np.errstate(invalid="ignore"):
        unsure = (low >= delta) & (low < delta + SAFETY * margin_gap(fine, coarse, eps) / r)
    return same & time_ok & (flags_f == flags_c) & ~unsure


def _take(raw, idx):
    return {k: v[..., idx] for k, v in raw.items() if isinstance(v, np.ndarray)}


def _put(dst, src, idx):
    for k, v in src.items():
        if isinstance(v, np.ndarray):
            dst[k][..., idx] = v
    return dst


def config_of(cfg) -> _adaptive.AdaptiveConfig:
    """The adaptive path's configuration for a simulate call's EngineConfig."""
    ref = cfg.reference
    return _adaptive.AdaptiveConfig(
        pair=PAIR,
        reference=ref,
        breaks=tuple(ref.breaks),
        records=cfg.records,
        dtype=cfg.dtype,
        record_periods=cfg.record_periods,
    )


def run(cfg, x0: np.ndarray, prm: dict, tf: float, tol: float, delta: float, devices=None):
    """Run flat lanes to tolerance: (raw, info). raw as rsjax._engine.run's, in input order, with the
    fine run's results and an ``unverified`` mask; info with the refinements and the steps."""
    acfg = config_of(cfg)
    order = PAIRS[acfg.pair].order
    n = x0.shape[0]
    eps, T = prm["eps"], prm["T"]
    rtol = np.full(n, KAPPA * tol)

    # the longest step follows the tolerance as the pair's own steps do (h ~ tol^(1 / (p + 1))):
    # with one cap for every run, the runs would take the same capped steps where the cap binds,
    # and share those steps' errors, which their difference cannot see
    shrink = RHO ** (-1.0 / (order + 1.0))
    hcap = np.full(n, H_MAX * shrink)

    def go(sel, rt, cap):
        sub = {k: v[sel] for k, v in prm.items()}
        return _adaptive.run(acfg, x0[sel], sub, tf, rt * eps[sel], rt, devices, hcap=cap)

    every = np.arange(n)
    # both runs in one batch: the kernel's blocks fill, and the tail of slow lanes is shared
    both = go(
        np.concatenate([every, every]),
        np.concatenate([rtol, RHO * rtol]),
        np.concatenate([hcap, hcap / shrink]),
    )
    fine, coarse = _take(both, every), _take(both, every + n)
    refined = np.zeros(n, np.int64)
    steps = fine["n_acc"] + coarse["n_acc"]
    pending = every
    ok = np.ones(n, bool)
    for it in range(MAX_REFINE + 1):
        f_p, c_p = _take(fine, pending), _take(coarse, pending)
        good = vouched(f_p, c_p, eps[pending], T[pending], tol, delta, order)
        ok[pending] = good
        bad = pending[~good]
        if bad.size == 0 or it == MAX_REFINE:
            break
        _put(coarse, _take(fine, bad), bad)
        rtol[bad] /= RHO
        hcap[bad] *= shrink
        new = go(bad, rtol[bad], hcap[bad])
        steps[bad] += new["n_acc"]
        _put(fine, new, bad)
        refined[bad] += 1
        pending = bad
    fine["unverified"] = ~ok
    with np.errstate(invalid="ignore", divide="ignore"):
        t_end = np.where(np.isnan(_time(fine)), tf, _time(fine))
        mean_step = np.where(fine["n_acc"] > 0, t_end / np.maximum(fine["n_acc"], 1), np.nan)
    info = dict(
        halvings=refined,
        unverified=int((~ok).sum()),
        dt_max=float(np.max(fine["h_big"])) if n else 0.0,
        dt_min=float(np.nanmin(mean_step)) if np.any(np.isfinite(mean_step)) else 0.0,
        steps=steps,
        steps_reported=fine["n_acc"],
    )
    return fine, info
