"""The host's schedule: segments of steps, each run by the fast kernel over the lanes still running,
then by the careful kernels over only the lanes the fast one flagged, gathered from every block and
device into one compact set; at the end the locate kernel over the lanes that entered the ball.

Lanes live on the host between segments, in the kernels' own layout (rsjax._engine._compile.Layout:
the float fields as the rows of one array, the integer and boolean ones as the rows of another, in
input order); each kernel call is handed a fixed-capacity set of the columns that need it, dealt
round-robin over the devices so that each device gets an equal share, and placed first so the
kernel steps only the blocks that hold one. A batch that never gets stiff builds and runs the fast
and locate kernels only.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import numpy as np

from ._compile import kernel, layout, prefetch, size_of
from ._config import CONVERGED, RUNNING, Const, EngineConfig, Lane
from ._kernels import HELD


class Dealt(NamedTuple):
    """Lanes placed for one kernel call: ``pos[i]`` is where lane ``idx[i]`` sits in the call."""

    idx: np.ndarray
    pos: np.ndarray


def _deal(idx: np.ndarray, size: int, n_dev: int) -> Dealt:
    i = np.arange(len(idx))
    return Dealt(idx, (i % n_dev) * size + i // n_dev)


class Schedule:
    """One run of flat host lanes (see rsjax._engine._layout.lanes_for) through the kernels."""

    def __init__(self, cfg: EngineConfig, lane: Lane, c: Const, n_p: int, n_dev: int):
        self.cfg, self.n_p, self.n_dev = cfg, int(n_p), n_dev
        self.n = lane.status.shape[0]
        self.layout, out = layout(cfg)
        self.F, self.N, self.SF, self.SI = self.layout.pack((lane, c), np.dtype(cfg.dtype))
        self.n_lane_f, self.n_lane_i = out.n_f, out.n_i
        # views of the rows: the schedule reads and writes its lanes through them
        self.lane, self.c = self.layout.unpack(self.F, self.N, self.SF, self.SI, cast=False)
        # padding lanes: already converged (so never stepped), with harmless constants
        pad_lane = jax.tree_util.tree_map(lambda v: np.zeros_like(v[:1]), lane)
        pad_lane = pad_lane._replace(status=np.full(1, CONVERGED, np.int8), hit_k=np.full(1, -2, np.int32))
        pad_c = jax.tree_util.tree_map(lambda v: np.ones_like(v[:1]) if np.ndim(v) else v, c)
        pad_c = pad_c._replace(
            nsteps=np.zeros_like(pad_c.nsteps) if np.ndim(c.nsteps) else c.nsteps,
            vmax=np.full_like(pad_c.vmax, np.inf),
        )
        self.pad_F, self.pad_N, _, _ = self.layout.pack((pad_lane, pad_c), np.dtype(cfg.dtype))
        self.nsteps = np.broadcast_to(self.c.nsteps, (self.n,))
        dtype = np.dtype(cfg.dtype)
        self.periods = np.full((cfg.record_periods, self.n), np.nan, dtype)
        self.store = np.full((cfg.n_store, 5, self.n), np.nan, dtype)

    def _calls(self, kind: str, idx: np.ndarray):
        """(kernel, dealt, F, N) for each turn of ``kind`` over the lanes ``idx``."""
        if not len(idx):
            return
        size = size_of(kind, self.cfg, -(-len(idx) // self.n_dev))
        fn = kernel(kind, self.cfg, self.n_dev, size)
        total = size * self.n_dev
        for lo in range(0, len(idx), total):
            dealt = _deal(idx[lo : lo + total], size, self.n_dev)
            F = np.repeat(self.pad_F, total, axis=1)
            N = np.repeat(self.pad_N, total, axis=1)
            F[:, dealt.pos] = self.F[:, dealt.idx]
            N[:, dealt.pos] = self.N[:, dealt.idx]
            yield fn, dealt, F, N

    def _put(self, Fo, No, dealt: Dealt, where=None):
        """Write a call's lanes back to the lanes they came from (only where ``where`` holds)."""
        idx, pos = (dealt.idx, dealt.pos) if where is None else (dealt.idx[where], dealt.pos[where])
        self.F[: self.n_lane_f, idx] = Fo[:, pos]
        self.N[: self.n_lane_i, idx] = No[:, pos]

    def _keep_store(self, seg_store, dealt: Dealt, k0: int, length: int, where=None):
        if not self.cfg.store_every:
            return
        m = self.cfg.store_every
        first = (k0 + m) // m - 1
        count = min((k0 + length) // m - first, self.cfg.n_store - first)
        if count <= 0:
            return
        idx, pos = (dealt.idx, dealt.pos) if where is None else (dealt.idx[where], dealt.pos[where])
        self.store[first : first + count, :, idx] = seg_store[:count][:, :, pos]

    def _careful_flag(self, Fo, No, dealt):
        """The careful flags of a fast call's lanes (the output lane's field, as the layout has it)."""
        out = layout(self.cfg)[1].unpack(Fo, No, None, None, cast=False)
        return out.careful[dealt.pos] != 0

    def segment(self, k0: int, length: int) -> None:
        lane, SF, SI = self.lane, self.SF, self.SI
        go = np.flatnonzero((lane.status == RUNNING) & (k0 < self.nsteps))
        # every segment starts with no step before it (the fast kernel tests each step's
        # predecessor) and no flag
        lane.careful[go] = 0
        lane.g_prev[go] = np.inf
        lane.d_prev[go] = 0.0
        steps = (k0, length, self.n_p)
        redo = []
        for fn, dealt, F, N in self._calls("fast", go):
            Fo, No, seg_store = fn(F, N, SF, SI, (1.0,), steps)
            keep = ~self._careful_flag(Fo, No, dealt)
            self._put(Fo, No, dealt, keep)
            self._keep_store(seg_store, dealt, k0, length, keep)
            redo.append(dealt.idx[~keep])
        redo = np.concatenate(redo) if redo else np.zeros(0, np.int64)
        if redo.size:
            stiff = []
            for fn, dealt, F, N in self._calls("careful", redo):
                Fo, No, seg_store, need_w = fn(F, N, SF, SI, (), steps)
                w = need_w[dealt.pos]
                self._put(Fo, No, dealt, ~w)
                self._keep_store(seg_store, dealt, k0, length, ~w)
                stiff.append(dealt.idx[w])
            for fn, dealt, F, N in self._calls("stiff", np.concatenate(stiff)):
                Fo, No, seg_store, _ = fn(F, N, SF, SI, (), steps)
                self._put(Fo, No, dealt)
                self._keep_store(seg_store, dealt, k0, length)
        assert not np.any(lane.status == HELD)
        # a lane that entered the ball will be located at the end: build its kernel meanwhile
        entered = lane.status[go] == CONVERGED
        if entered.any():
            w = lane.hit_w[go][entered] != 0
            for kind, some in (("locate", not w.all()), ("locate_w", w.any())):
                if some:
                    prefetch(kind, self.cfg, self.n_dev, size_of(kind, self.cfg))
        k_end = k0 + length
        i = k_end // self.n_p - 1
        if k_end % self.n_p == 0 and 0 <= i < self.cfg.record_periods:
            rec = (lane.status == RUNNING) & (k_end <= self.nsteps)
            s = np.stack(list(lane.s))[:, rec]
            self.periods[i, rec] = np.sqrt((s**2).sum(axis=0))

    def run(self, max_steps: int) -> dict:
        k0 = 0
        while k0 < max_steps and np.any((self.lane.status == RUNNING) & (k0 < self.nsteps)):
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
        done = lane.status == CONVERGED
        w = lane.hit_w != 0
        for kind, which in (("locate", done & ~w), ("locate_w", done & w)):
            for fn, dealt, F, N in self._calls(kind, np.flatnonzero(which)):
                out = fn(F, N, self.SF, self.SI, (), (self.n_p,))
                state[:, dealt.idx] = out.state[:, dealt.pos]
                for dst, src in ((tau, out.tau_hit), (part, out.effort), (entry, out.entry_n2)):
                    dst[dealt.idx] = src[dealt.pos]
        return dict(
            state=state,
            status=lane.status.astype(np.int8),
            hit_k=lane.hit_k.copy(),
            tau_hit=tau,
            entry_n2=entry,
            prior_n2=lane.prior.copy(),
            w_used=lane.w_used != 0,
            effort=lane.effort + part,
            n2max=lane.n2max.copy(),
            peak_u=lane.peak_u.copy(),
            peak_v=lane.peak_v.copy(),
            periods=self.periods,
            store=self.store,
        )
