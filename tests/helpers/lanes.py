"""The near-miss contract on stored lanes (tests/data/near_miss_lanes.json, adaptive_lanes.json):
every hitting time within its bound of the lane's reference, or flagged ``near_miss``. Used by
tests/engine/test_near_miss.py and test_adaptive.py on their lanes, which carry the same fields
(ic, kind, t, conv, entry, prior, n)."""

from __future__ import annotations

import numpy as np


def errors(sol, lanes) -> np.ndarray:
    """|t - t_ref| per lane: 0 where neither converged, inf where exactly one did (or failed)."""
    t = np.where(sol.converged, sol.hitting_time, np.nan)
    err = np.abs(t - lanes.t)
    both_not = ~sol.converged & ~lanes.conv & (np.asarray(sol.status_names) == "not_converged")
    return np.where(both_not, 0.0, np.where(np.isnan(err), np.inf, err))


def table(sol, lanes, rows) -> str:
    return "\n".join(
        f"  ic {lanes.ic[j]:3d} ({lanes.kind[j]:6s}): {sol.status_names[j]} t={sol.hitting_time[j]:.6f} "
        f"ref={lanes.t[j]:.6f} err={abs(sol.hitting_time[j] - lanes.t[j]):.3e} "
        f"near_miss={bool(sol.near_miss[j])} entry_margin={sol.entry_margin[j]:.3e} "
        f"(ref {lanes.entry[j]:.3e}) prior_margin={sol.prior_margin[j]:.3e} "
        f"(ref {lanes.prior[j]:.3e})"
        for j in rows
    )


def check_contract(sol, lanes, bound: float, what: str):
    flagged = np.asarray(sol.near_miss, dtype=bool)
    err = errors(sol, lanes)
    bad = np.flatnonzero(~flagged & ~(err <= bound))
    unflagged = err[~flagged]
    head = (
        f"{what}: {int(flagged.sum())}/{lanes.n} flagged, max unflagged error "
        f"{(unflagged.max() if unflagged.size else 0.0):.3e} s (bound {bound:g} s), "
        f"{bad.size} unflagged lanes off or with the wrong status"
    )
    assert bad.size == 0, (
        head + ":\n" + table(sol, lanes, bad) + "\nflagged:\n" + table(sol, lanes, np.flatnonzero(flagged))
    )
