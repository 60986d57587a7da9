"""simulate(..., tol=): the fixed step chosen per trajectory so that its hitting time is within tol
seconds of the exact solution's, checked by step doubling, or else flagged near_miss.

Each trajectory starts at the step the a-priori rule gives for tol and its own period T (so the
choice depends on nothing but the trajectory: a batch split any way gives the same steps), and is
run at that step and at twice it. Richardson's estimate of the finer run's error in the hitting
time, |t_h - t_2h| / (2^p - 1) for a method of order p (3 for a trajectory that took Rosenbrock-W
steps anywhere), must be within tol, and both runs must agree on the status and on the near-miss
flag. A trajectory that fails is rerun at half its step (the old
run becoming the coarse one), up to MAX_HALVINGS times; one still failing then is flagged near_miss.
Where both runs enter through different minima of |x^| (hitting times T/2 apart: a difference above
T/8 is taken as that) the trajectory is refined, never accepted, whatever tol. Substeps the careful
path splits off for stiffness are about the same in both runs, so their error is not what the
doubling sees; it is small because they are (bound x substep <= stiff_limit).
"""

from __future__ import annotations

import numpy as np

from . import _engine
from ._margins import WINDOW, margins, near_miss
from ._params import MAX_HALVINGS, steps_for_tol
from ._rosenbrock import ORDER as W_ORDER
from ._steppers import TABLEAUX


def _time(raw):
    hit = np.where(raw["hit_k"] >= 0, raw["hit_k"] * raw["h"] + raw["tau_hit"], 0.0)
    return np.where(raw["status"] == _engine.CONVERGED, hit, np.nan)


def _near(raw, eps, delta):
    return near_miss(*margins(raw, eps), delta)


# A flagged margin must exceed the runs' estimate of its error by this factor (Richardson's estimate
# is asymptotic: at coarse steps it can fall short of the error by a small factor).
SAFETY = 2.0


def margin_error(fine, coarse, eps, richardson):
    """Richardson's estimate of the finer run's error in a lane's margins (in units of eps):
    |fine - coarse| / richardson for the entry margin and for the prior one, the larger of the two.
    A prior approach measured in one run only (within WINDOW of eps there, past it in the other)
    differs by at least its distance to WINDOW."""
    ef, pf = margins(fine, eps)
    ec, pc = margins(coarse, eps)
    with np.errstate(invalid="ignore"):
        d_entry = np.where(np.isfinite(ef) & np.isfinite(ec), np.abs(ef - ec), 0.0)
        one = np.isfinite(pf) != np.isfinite(pc)
        d_prior = np.where(
            np.isfinite(pf) & np.isfinite(pc), np.abs(pf - pc), np.where(one, WINDOW - np.fmin(pf, pc), 0.0)
        )
    return np.maximum(d_entry, d_prior) / richardson


def unsure(fine, coarse, eps, delta, richardson):
    """Lanes whose smallest margin is outside the fixed near-miss margin delta but within delta plus
    SAFETY times its estimated error: the step cannot say whether that dip entered (or that
    approach stayed outside), so neither the hitting time nor the flag can be vouched for."""
    ef, pf = margins(fine, eps)
    low = np.fmin(np.where(np.isnan(ef), np.inf, ef), pf)
    return (low >= delta) & (low < delta + SAFETY * margin_error(fine, coarse, eps, richardson))


# The screen of recheck(): margins below delta + SCREEN * (h / T)^p (at most WINDOW) are rechecked. It
# bounds the error of a margin from above, with a wide allowance, for the gains rsjax is used at; the
# recheck itself, not this bound, decides which lanes are flagged.
SCREEN = 3e6


def recheck(cfg, x0: np.ndarray, prm: dict, raw: dict, n_p: int, tf: float, delta: float, devices=None):
    """Fixed step: the lanes whose margin is small enough for the step's error to matter (below
    delta + SCREEN (h / T)^p) are refined: run again at half the step, whose results they report
    (where that bound is below delta, at fine steps, they are flagged instead).
    A refined lane is flagged (raw["unverified"]) where its margin lies within its estimated error
    (Richardson's, from the two runs) of delta, or where the two runs disagree on the status or on
    the pass that entered. Then near_miss means the same at every dt, and no unflagged hitting
    time hangs on the step. Returns the number of lanes refined."""
    order = TABLEAUX[cfg.method].order
    eps = prm["eps"]
    entry, prior = margins(raw, eps)
    low = np.fmin(np.where(np.isnan(entry), np.inf, entry), prior)
    bound = SCREEN * (raw["h"] / prm["T"]) ** order
    within = (low >= delta) & (low < np.minimum(WINDOW, delta + bound))
    # Where the bound is below delta itself (fine steps: at dt 0.01 it is about delta / 4), the few
    # lanes within it are flagged as they are: a rerun would cost the whole horizon's steps (the
    # kernels' cost per step hardly depends on how many lanes they carry) to clear a lane or two.
    fine_step = bound < delta
    raw["unverified"] = within & fine_step
    sel = np.flatnonzero(within & ~fine_step)
    if sel.size == 0:
        return 0
    fine = _engine.run(cfg, x0[sel], {k: v[sel] for k, v in prm.items()}, 2 * n_p, tf, devices)
    here = _take(raw, sel)
    p_lane = np.where(fine["w_used"] | here["w_used"], min(order, W_ORDER), order)
    t_h, t_fine = _time(here), _time(fine)
    with np.errstate(invalid="ignore"):
        other_pass = np.abs(t_h - t_fine) >= prm["T"][sel] / 8
    bad = (
        (here["status"] != fine["status"])
        | other_pass
        | unsure(fine, here, eps[sel], delta, 2.0**p_lane - 1.0)
    )
    for k, v in fine.items():
        if k != "store":  # a stored trajectory stays the one of the step asked for
            raw[k][..., sel] = v
    raw["unverified"][sel] = bad
    return int(sel.size)


def _run(cfg, x0, prm, sel, n_p, tf, devices):
    """The engine on the lanes ``sel`` (its kernels have fixed sizes: a refinement of a few lanes
    reuses the programs of the first run)."""
    return _engine.run(cfg, x0[sel], {k: v[sel] for k, v in prm.items()}, n_p, tf, devices)


def _take(raw, idx):
    return {k: v[..., idx] for k, v in raw.items()}


def _put(dst, src, idx):
    for k, v in src.items():
        dst[k][..., idx] = v


def run(cfg, x0: np.ndarray, prm: dict, tf: float, tol: float, delta: float, devices=None):
    """Run flat lanes to tolerance. Returns (raw, info): raw as rsjax._engine.run's, in input
    order, with the finer run's results and an ``unverified`` mask; info with the steps used."""
    n = x0.shape[0]
    order = TABLEAUX[cfg.method].order
    n_p = steps_for_tol(tol, prm["T"], cfg.method)
    raw = None
    halvings = np.zeros(n, np.int64)
    pending = np.arange(n)
    coarse = None
    for it in range(MAX_HALVINGS + 1):
        fine = {}
        coarse_new = {}
        # lanes with the same steps per period share one engine run (the reference table)
        for m in np.unique(n_p[pending]):
            sel = pending[n_p[pending] == m]
            fine[m] = (sel, _run(cfg, x0, prm, sel, int(m), tf, devices))
            if coarse is None:
                coarse_new[m] = (sel, _run(cfg, x0, prm, sel, int(m) // 2, tf, devices))
        f_all = _gather(fine, pending)
        c_all = _gather(coarse_new, pending) if coarse is None else _take(coarse, pending)
        if raw is None:
            raw = {k: np.empty(v.shape[:-1] + (n,), v.dtype) for k, v in f_all.items()}
        _put(raw, f_all, pending)
        tf_, tc_ = _time(f_all), _time(c_all)
        eps = prm["eps"][pending]
        # a trajectory that took W steps (order 3) somewhere in either run gets that order's factor
        p_lane = np.where(f_all["w_used"] | c_all["w_used"], min(order, W_ORDER), order)
        with np.errstate(invalid="ignore"):
            diff = np.abs(tf_ - tc_)
            est = diff / (2.0**p_lane - 1.0)
        same_status = f_all["status"] == c_all["status"]
        # entries through different minima of |x^| (T/2 apart) are never accepted, whatever tol
        same_pass = np.isnan(tf_) | (diff < prm["T"][pending] / 8)
        ok = same_status & (np.isnan(tf_) | ((est <= tol) & same_pass))
        ok &= _near(f_all, eps, delta) == _near(c_all, eps, delta)
        # and no margin within the runs' own estimate of its error: there the pass that entered
        # (or the approach that stayed outside) is not decided by the step
        ok &= ~unsure(f_all, c_all, eps, delta, 2.0**p_lane - 1.0)
        fails = pending[~ok]
        if fails.size == 0 or it == MAX_HALVINGS:
            break
        # the finer run becomes the coarse one of the next round
        coarse = {k: np.empty(v.shape[:-1] + (n,), v.dtype) for k, v in f_all.items()}
        _put(coarse, f_all, pending)
        n_p = n_p.copy()
        n_p[fails] *= 2
        halvings[fails] += 1
        pending = fails
    unverified = np.zeros(n, bool)
    unverified[fails] = True
    raw["unverified"] = unverified
    info = dict(
        halvings=halvings,
        unverified=int(unverified.sum()),
        dt_max=float(np.max(raw["h"])),
        dt_min=float(np.min(raw["h"])),
    )
    return raw, info


def _gather(groups, pending):
    """Results of the groups' runs, laid out in the order of ``pending``."""
    pos = {int(i): j for j, i in enumerate(pending)}
    out = None
    for sel, r in groups.values():
        if out is None:
            out = {k: np.empty(v.shape[:-1] + (len(pending),), v.dtype) for k, v in r.items()}
        where = np.fromiter((pos[int(i)] for i in sel), np.int64, len(sel))
        for k, v in r.items():
            out[k][..., where] = v
    return out
