"""The host's schedule: segments of steps, each run by the fast kernel over the lanes still running,
then by the careful kernels over only the lanes the fast one flagged, gathered from every block and
device into one compact set; at the end the locate kernel over the lanes that entered the ball.

Lanes live on the host between segments (numpy arrays in input order); each kernel call is handed
a fixed-capacity set of the lanes that need it, dealt round-robin over the devices so that each
device gets an equal share, and placed first so the kernel steps only the blocks that hold one.
A batch that never gets stiff or near the ball builds and runs the fast kernel only.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import numpy as np

from ._compile import kernel, prefetch, size_of
from ._config import CONVERGED, RUNNING, Const, EngineConfig, Lane
from ._kernels import HELD, Located, store_slots


class Dealt(NamedTuple):
    """Lanes placed for one kernel call: ``pos[i]`` is where lane ``idx[i]`` sits in the call."""

    idx: np.ndarray
    pos: np.ndarray


def _deal(idx: np.ndarray, size: int, n_dev: int) -> Dealt:
    i = np.arange(len(idx))
    return Dealt(idx, (i % n_dev) * size + i // n_dev)


def _fill(tree, pad, dealt: Dealt, total: int):
    """The lanes dealt, in a call's layout: padding lanes elsewhere (shared 0-d leaves as they are)."""
    def one(a, p):
        if np.ndim(a) == 0:
            return a
        out = np.full(a.shape[:-1] + (total,), p, a.dtype)
        out[..., dealt.pos] = a[..., dealt.idx]
        return out
    return jax.tree_util.tree_map(one, tree, pad)


def _put(tree, out, dealt: Dealt, where=None):
    """Write the call's results back to the lanes they came from (only where ``where`` holds)."""
    idx, pos = (dealt.idx, dealt.pos) if where is None else (dealt.idx[where], dealt.pos[where])

    def one(a, v):
        if np.ndim(a) == 0:
            return
        a[..., idx] = np.asarray(v)[..., pos]
    jax.tree_util.tree_map(one, tree, out)


def _padding(lane: Lane, c: Const) -> tuple:
    """Values of padding lanes: already converged (so never stepped), with harmless constants."""
    pl = jax.tree_util.tree_map(lambda a: 0, lane)._replace(status=CONVERGED, hit_k=-2)
    pc = jax.tree_util.tree_map(lambda a: 1, c)._replace(nsteps=0, vmax=np.inf)
    return pl, pc


class Schedule:
    """One run of flat host lanes (see rsjax._engine._layout.prepare) through the kernels."""

    def __init__(self, cfg: EngineConfig, lane: Lane, c: Const, n_p: int, n_dev: int):
        self.cfg, self.lane, self.c, self.n_p, self.n_dev = cfg, lane, c, int(n_p), n_dev
        self.n = lane.status.shape[0]
        self.pad = _padding(lane, c)
        dtype = np.dtype(cfg.dtype)
        self.periods = np.full((cfg.record_periods, self.n), np.nan, dtype)
        self.store = np.full((cfg.n_store, 5, self.n), np.nan, dtype)

    def _calls(self, kind: str, idx: np.ndarray):
        """(kernel, dealt, lanes, consts) for each turn of ``kind`` over the lanes ``idx``."""
        if not len(idx):
            return
        size = size_of(kind, self.cfg)
        fn = kernel(kind, self.cfg, self.n_dev, size)
        total = size * self.n_dev
        for lo in range(0, len(idx), total):
            dealt = _deal(idx[lo:lo + total], size, self.n_dev)
            yield fn, dealt, _fill(self.lane, self.pad[0], dealt, total), _fill(self.c, self.pad[1], dealt, total)

    def _keep_store(self, seg_store, dealt: Dealt, k0: int, length: int, where=None):
        if not self.cfg.store_every:
            return
        m = self.cfg.store_every
        first = (k0 + m) // m - 1
        count = min((k0 + length) // m - first, self.cfg.n_store - first)
        if count <= 0:
            return
        idx, pos = (dealt.idx, dealt.pos) if where is None else (dealt.idx[where], dealt.pos[where])
        self.store[first:first + count, :, idx] = np.asarray(seg_store)[:count][:, :, pos]

    def segment(self, k0: int, length: int) -> None:
        lane, c = self.lane, self.c
        go = np.flatnonzero((lane.status == RUNNING) & (k0 < np.broadcast_to(c.nsteps, (self.n,))))
        # every segment starts with no step before it (the fast kernel tests each step's
        # predecessor) and no flag
        lane.careful[go] = False
        lane.g_prev[go] = np.inf
        lane.d_prev[go] = 0.0
        redo = []
        for fn, dealt, lb, cb in self._calls("fast", go):
            out, seg_store = fn(lb, cb, np.int32(k0), np.int32(length), np.int32(self.n_p),
                                np.asarray(1.0, self.cfg.dtype))
            flagged = np.asarray(out.careful)[dealt.pos]
            keep = ~flagged
            _put(lane, out, dealt, keep)
            self._keep_store(seg_store, dealt, k0, length, keep)
            redo.append(dealt.idx[flagged])
        redo = np.concatenate(redo) if redo else np.zeros(0, np.int64)
        if redo.size:
            stiff = []
            for fn, dealt, lb, cb in self._calls("careful", redo):
                out, seg_store, need_w = fn(lb, cb, np.int32(k0), np.int32(length), np.int32(self.n_p))
                w = np.asarray(need_w)[dealt.pos]
                _put(lane, out, dealt, ~w)
                self._keep_store(seg_store, dealt, k0, length, ~w)
                stiff.append(dealt.idx[w])
            stiff = np.concatenate(stiff) if stiff else np.zeros(0, np.int64)
            for fn, dealt, lb, cb in self._calls("stiff", stiff):
                out, seg_store, _ = fn(lb, cb, np.int32(k0), np.int32(length), np.int32(self.n_p))
                _put(lane, out, dealt)
                self._keep_store(seg_store, dealt, k0, length)
        assert not np.any(lane.status == HELD)
        # a lane that entered the ball will be located at the end: build its kernel meanwhile
        entered = lane.status[go] == CONVERGED
        if entered.any():
            w = lane.hit_w[go][entered]
            for kind, some in (("locate", ~w.all()), ("locate_w", w.any())):
                if some:
                    prefetch(kind, self.cfg, self.n_dev, size_of(kind, self.cfg))
        k_end = k0 + length
        i = k_end // self.n_p - 1
        if k_end % self.n_p == 0 and 0 <= i < self.cfg.record_periods:
            s = np.stack(list(lane.s))
            rec = (lane.status == RUNNING) & (k_end <= c.nsteps)
            self.periods[i, rec] = np.sqrt((s[:, rec] ** 2).sum(axis=0))

    def run(self, max_steps: int) -> dict:
        k0 = 0
        nsteps = np.broadcast_to(self.c.nsteps, (self.n,))
        while k0 < max_steps and np.any((self.lane.status == RUNNING) & (k0 < nsteps)):
            length = min(self.cfg.segment, self.n_p - k0 % self.n_p)
            self.segment(k0, length)
            k0 += length
        return self.located()

    def located(self) -> dict:
        lane = self.lane
        dtype = np.dtype(self.cfg.dtype)
        state = np.stack(list(lane.s)).astype(dtype)
        tau = np.zeros(self.n, dtype)
        part = np.zeros(self.n, dtype)
        entry = np.full(self.n, np.nan, dtype)
        found = Located(state, tau, part, entry)
        done = lane.status == CONVERGED
        for kind, which in (("locate", done & ~lane.hit_w), ("locate_w", done & lane.hit_w)):
            for fn, dealt, lb, cb in self._calls(kind, np.flatnonzero(which)):
                _put(found, fn(lb, cb, np.int32(self.n_p)), dealt)
        return dict(state=state, status=lane.status, hit_k=lane.hit_k, tau_hit=tau, entry_n2=entry,
                    prior_n2=lane.prior, w_used=lane.w_used, effort=lane.effort + part, n2max=lane.n2max,
                    peak_u=lane.peak_u, peak_v=lane.peak_v, periods=self.periods, store=self.store)
