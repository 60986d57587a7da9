"""How close a hitting time came to being another: the watched window around eps, the two margins
of a trajectory, and the near-miss rule on them. Shared by the engine (which watches the window),
simulate(tol=) (which compares runs by their flags) and Solution (which reports them)."""

from __future__ import annotations

import numpy as np

from ._status import Status

# |x^| within this relative window of eps is watched closely: the careful path measures every
# approach that comes this close (Solution.prior_margin), and finds every dip into the ball
WINDOW = 0.025


def margins(res, eps):
    """(entry_margin, prior_margin) of Solution from an EngineResult's per-lane depths: NaN entry margins
    where a lane did not converge, +inf prior margins past the window (the careful path measures
    every minimum it meets, the fast path only those within it: past it, which ones are seen
    depends on the step, so none is reported)."""
    converged = res.status == Status.CONVERGED
    with np.errstate(invalid="ignore"):
        entry = np.where(converged, 1.0 - np.sqrt(res.entry_n2) / eps, np.nan)
        prior = np.sqrt(res.prior_n2) / eps - 1.0
    return entry, np.where(prior > WINDOW, np.inf, prior)


def near_miss(entry_margin, prior_margin, delta):
    """Solution.near_miss from the two margins (a NaN entry margin, no entry, never flags)."""
    with np.errstate(invalid="ignore"):
        return (entry_margin < delta) | (prior_margin < delta)


def margin_gap(fine, coarse, eps):
    """The largest difference between two runs' margins of each lane (entry and prior, in units of
    eps): what the certificate (rsjax._engine._certify) estimates a margin's error from. An approach
    measured in one run only (within WINDOW of eps there, past it in the other) differs by at least
    its distance to WINDOW."""
    ef, pf = margins(fine, eps)
    ec, pc = margins(coarse, eps)
    with np.errstate(invalid="ignore"):
        d_entry = np.where(np.isfinite(ef) & np.isfinite(ec), np.abs(ef - ec), 0.0)
        one = np.isfinite(pf) != np.isfinite(pc)
        d_prior = np.where(
            np.isfinite(pf) & np.isfinite(pc), np.abs(pf - pc), np.where(one, WINDOW - np.fmin(pf, pc), 0.0)
        )
    return np.maximum(d_entry, d_prior)
