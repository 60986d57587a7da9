"""The fixed step's near-miss check (simulate(dt=)): the lanes whose smallest margin is within
reach of the step's error are refined at half the step, and flagged where the two runs cannot
vouch for the pass that entered. Richardson's estimate |fine - coarse| / (2^p - 1) of the finer
run's error in a margin, for a method of order p (3 for a trajectory that took Rosenbrock-W steps
anywhere), decides. simulate(tol=) has its own certificate (rsjax._engine._tol).
"""

from __future__ import annotations

import numpy as np

from . import _engine
from ._margins import WINDOW, margin_gap, margins
from ._rosenbrock import ORDER as W_ORDER
from ._steppers import TABLEAUX


def _time(raw):
    hit = np.where(raw["hit_k"] >= 0, raw["hit_k"] * raw["h"] + raw["tau_hit"], 0.0)
    return np.where(raw["status"] == _engine.CONVERGED, hit, np.nan)


# A flagged margin must exceed the runs' estimate of its error by this factor (Richardson's estimate
# is asymptotic: at coarse steps it can fall short of the error by a small factor).
SAFETY = 2.0


def margin_error(fine, coarse, eps, richardson):
    """Richardson's estimate of the finer run's error in a lane's margins (in units of eps): their
    largest difference between the runs (rsjax._margins.margin_gap) over ``richardson``."""
    return margin_gap(fine, coarse, eps) / richardson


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


def _take(raw, idx):
    return {k: v[..., idx] for k, v in raw.items()}
