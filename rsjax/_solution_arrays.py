"""The per-trajectory arrays of a Solution that follow from an EngineResult beyond a reshape: the
period norms and the stored trajectory, each masked where the trajectory had stopped."""

from __future__ import annotations

import numpy as np

from ._status import Status


def period_norms(res, T, final, hitting) -> np.ndarray:
    """|x^(kT)| (n, K): a converged trajectory is frozen from its hitting time on, at its final
    state; NaN past the horizon, and from a failure on."""
    K = res.periods.shape[0]
    pn = res.periods.T.copy()
    tk = (np.arange(1, K + 1)[None, :]) * T[:, None]
    norm_final = np.sqrt((final**2).sum(axis=1))
    converged = res.status == Status.CONVERGED
    pn = np.where(converged[:, None] & (tk >= hitting[:, None]), norm_final[:, None], pn)
    pn = np.where(tk > res.horizon[:, None] + 1e-9 * res.step[:, None], np.nan, pn)
    failed = res.status == Status.FAILED
    return np.where(failed[:, None] & (tk >= res.t_event[:, None]), np.nan, pn)


def stored(res, flat_x, final, hitting, m: int) -> tuple[np.ndarray, np.ndarray]:
    """(times (n, 1 + S), states (n, 1 + S, 5)) of the states kept every m steps, the initial state
    first: filled once and masked in place (a batch that keeps every state holds tens of MB here,
    and each copy of it costs)."""
    n, n_store = flat_x.shape[0], res.store.shape[0]
    st = np.empty((n, n_store + 1, 5), np.result_type(res.store, flat_x))
    st[:, 0] = flat_x
    # the engine's (S, 5, n), transposed a few slots at a time: a block that fits in cache
    # transposes ten times faster than the whole array in one strided pass
    for j in range(0, n_store, 64):
        st[:, 1 + j : 65 + j] = np.moveaxis(res.store[j : j + 64], 2, 0)
    steps = np.arange(1, n_store + 1)[None, :] * m
    ts = np.concatenate([np.zeros((n, 1)), steps * res.step[:, None]], axis=1)
    frozen = (res.status == Status.CONVERGED)[:, None] & (ts >= hitting[:, None])
    np.copyto(st, final[:, None, :], where=frozen[..., None])
    failed = (res.status == Status.FAILED)[:, None]
    dead = (failed & (ts >= res.t_event[:, None])) | (ts > res.horizon[:, None] + 1e-9)
    np.copyto(st, np.nan, where=dead[..., None])
    return ts, st
