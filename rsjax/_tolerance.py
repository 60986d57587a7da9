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
from ._rosenbrock import ORDER as W_ORDER
from ._margins import margins, near_miss
from ._steppers import TABLEAUX

MAX_HALVINGS = 3
# The a-priori step for tol = 1e-3 s with RK4 (hitting-time error about C h^4): the step at which
# the paper's point and the unit sphere need few refinements; the check, not this rule, is what
# vouches for the result.
H_AT_1E3 = 0.025
MIN_STEPS = 32          # the coarse run keeps at least MIN_STEPS / 2 steps per period


def steps_for_tol(tol: float, T: np.ndarray, method: str) -> np.ndarray:
    """The a-priori steps per period for tol, per trajectory: a multiple of 4 (the coarse run's
    count stays even, so T/2, where the paper's reference has kinks, is on both grids)."""
    order = TABLEAUX[method].order
    h = H_AT_1E3 * (tol / 1e-3) ** (1.0 / order)
    return np.maximum(MIN_STEPS, 4 * np.ceil(T / (4.0 * h) - 1e-9)).astype(np.int64)


def _time(raw):
    hit = np.where(raw["hit_k"] >= 0, raw["hit_k"] * raw["h"] + raw["tau_hit"], 0.0)
    return np.where(raw["status"] == _engine.CONVERGED, hit, np.nan)


def _near(raw, eps, delta):
    return near_miss(*margins(raw, eps), delta)


def _run(cfg, x0, prm, sel, n_p, tf, devices):
    """The engine on the lanes ``sel``, padded to a power of two, so the few lanes a refinement
    reruns reuse one compiled program per size class instead of one per count."""
    size = 1 << max(3, (len(sel) - 1).bit_length())
    return _engine.run(cfg, x0[sel], {k: v[sel] for k, v in prm.items()}, n_p, tf, devices, lanes=size)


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
            est = diff / (2.0 ** p_lane - 1.0)
        same_status = f_all["status"] == c_all["status"]
        # entries through different minima of |x^| (T/2 apart) are never accepted, whatever tol
        same_pass = np.isnan(tf_) | (diff < prm["T"][pending] / 8)
        ok = same_status & (np.isnan(tf_) | ((est <= tol) & same_pass))
        ok &= _near(f_all, eps, delta) == _near(c_all, eps, delta)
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
    info = dict(halvings=halvings, unverified=int(unverified.sum()),
                dt_max=float(np.max(raw["h"])), dt_min=float(np.min(raw["h"])))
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
