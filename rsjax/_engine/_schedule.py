"""The fixed step's stepper: segments of steps, each run by the fast kernel over the lanes still
running, then by the careful kernels over only the lanes the fast one flagged, gathered from every
block and device into one compact set; at the end the locate kernel over the lanes that entered the
ball. Lanes live on the host between segments (rsjax._engine._drive.HostLanes). A batch that never
gets stiff builds and runs the fast and locate kernels only.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .._params import Params
from ._compile import prefetch, size_of
from ._config import CONVERGED, RUNNING, SHARED, Const, EngineConfig, Lane, active
from ._drive import Dealt, HostLanes, pad_of
from ._kernels import HELD, layouts
from ._layout import initial_of, start_of
from ._result import EngineResult


def lanes_for(cfg: EngineConfig, x0: np.ndarray, prm: Params, n_p: int, tf: float):
    """The host lanes of flat x0 (N, 5) and prm, a dict of (N,) float64 arrays k_u, k_v, M, T, eps:
    (cfg, lane, const, h, nsteps). Where every lane has the same parameters they are passed as
    scalars (EngineConfig.shared)."""
    shared = cfg.shared and all(np.all(a == a[0]) for a in prm)
    cfg = dataclasses.replace(cfg, shared=bool(shared))
    h = prm.T / n_p
    nsteps = np.ceil(tf / h - 1e-9).astype(np.int64)
    start = start_of(x0, prm.eps)
    lane = initial_of(Lane, start, cfg.dtype)
    values = dict(
        k_u=prm.k_u,
        k_v=prm.k_v,
        M=prm.M,
        T=prm.T,
        eps2=prm.eps**2,
        h=h,
        nsteps=nsteps,
        vmax=0.5 * start.n2 * (1 + cfg.v_rtol) + 1e-300,
    )
    const = initial_of(Const, start, cfg.dtype, values)
    if shared:
        const = const._replace(**{f: np.asarray(getattr(const, f)[0]) for f in SHARED})
    return cfg, lane, const, h, nsteps


class Schedule:
    """One run of flat host lanes through the fixed step's kernels (a Stepper)."""

    def __init__(self, cfg: EngineConfig, x0: np.ndarray, prm: Params, n_p: int, tf: float, n_dev: int):
        cfg, lane, c, self.h, nsteps = lanes_for(cfg, x0, prm, n_p, tf)
        # the fields the fixed step does not read are left at their defaults: they compile nothing
        self.cfg = dataclasses.replace(cfg, stepper="fixed", pair=EngineConfig.pair)
        if self.cfg.segment % 2:
            raise ValueError(f"segment: the fast kernel steps in pairs; got {self.cfg.segment}")
        self.n_p, self.n_dev, self.k0 = int(n_p), n_dev, 0
        pad_lane, pad_c = pad_of(lane, c, status=CONVERGED, hit_k=-2)
        pad_c = pad_c._replace(
            nsteps=np.zeros_like(pad_c.nsteps) if np.ndim(c.nsteps) else c.nsteps,
            vmax=np.full_like(pad_c.vmax, np.inf),
        )
        self.host = HostLanes(layouts(self.cfg), lane, c, (pad_lane, pad_c), cfg.dtype)
        self.nsteps = np.broadcast_to(nsteps, (self.host.n,))
        self.max_steps = int(self.nsteps.max()) if self.host.n else 0
        dtype = np.dtype(cfg.dtype)
        self.periods = np.full((cfg.record_periods, self.host.n), np.nan, dtype)
        self.store = np.full((cfg.n_store, 5, self.host.n), np.nan, dtype)

    @property
    def lane(self) -> Lane:
        return self.host.lane

    def running(self) -> np.ndarray:
        if self.k0 >= self.max_steps:
            return np.zeros(0, np.int64)
        return np.flatnonzero(active(self.lane, self.host.c, self.k0))

    def advance(self, idx: np.ndarray) -> None:
        length = min(self.cfg.segment, self.n_p - self.k0 % self.n_p)
        assert length % 2 == 0, "segments end on period boundaries of an even grid"
        self.segment(idx, self.k0, length)
        self.k0 += length

    def _keep_store(self, seg_store, dealt: Dealt, k0: int, length: int, where=None) -> None:
        if not self.cfg.store_every:
            return
        m = self.cfg.store_every
        first = (k0 + m) // m - 1
        count = min((k0 + length) // m - first, self.cfg.n_store - first)
        if count <= 0:
            return
        idx, pos = (dealt.idx, dealt.pos) if where is None else (dealt.idx[where], dealt.pos[where])
        self.store[first : first + count, :, idx] = seg_store[:count][:, :, pos]

    def _careful_flag(self, Fo, No, dealt: Dealt) -> np.ndarray:
        """The careful flags of a fast call's lanes (the output lane's field, as the layout has it)."""
        out = layouts(self.cfg)[1].unpack(Fo, No, None, None, cast=False)
        return out.careful[dealt.pos] != 0

    def _run(self, kind: str, idx: np.ndarray, k0: int, length: int, split) -> list[np.ndarray]:
        """One kind of kernel over the lanes idx; ``split(outputs, dealt)`` says which lanes of a
        call go on to the next kind (their results are not kept here). Returns those lanes."""
        host, steps, fsc = self.host, (k0, length, self.n_p), (1.0,) if kind == "fast" else ()
        onward = []
        for fn, dealt, F, N in host.calls(kind, self.cfg, idx, self.n_dev):
            Fo, No, seg_store, *rest = fn(F, N, host.SF, host.SI, fsc, steps)
            moved = split(Fo, No, rest, dealt)
            host.put(Fo, No, dealt, ~moved)
            self._keep_store(seg_store, dealt, k0, length, ~moved)
            onward.append(dealt.idx[moved])
        return onward

    def segment(self, go: np.ndarray, k0: int, length: int) -> None:
        lane = self.lane
        # every segment starts with no step before it (the fast kernel tests each step's
        # predecessor) and no flag
        lane.careful[go] = 0
        lane.g_prev[go] = np.inf
        lane.d_prev[go] = 0.0
        redo = self._run("fast", go, k0, length, lambda Fo, No, _r, d: self._careful_flag(Fo, No, d))
        redo = np.concatenate(redo) if redo else np.zeros(0, np.int64)
        if redo.size:
            stiff = self._run("careful", redo, k0, length, lambda _F, _N, r, d: r[0][d.pos])
            never = np.zeros(0, np.int64)
            self._run("stiff", np.concatenate(stiff) if stiff else never, k0, length, _none)
        assert not np.any(lane.status == HELD)
        self._prefetch_locate(go)
        self._record_period(k0 + length)

    def _prefetch_locate(self, go: np.ndarray) -> None:
        """A lane that entered the ball will be located at the end: build its kernel meanwhile."""
        entered = self.lane.status[go] == CONVERGED
        if entered.any():
            w = self.lane.hit_w[go][entered] != 0
            for kind, some in (("locate", not w.all()), ("locate_w", w.any())):
                if some:
                    prefetch(kind, self.cfg, self.n_dev, size_of(kind, self.cfg))

    def _record_period(self, k_end: int) -> None:
        i = k_end // self.n_p - 1
        if k_end % self.n_p == 0 and 0 <= i < self.cfg.record_periods:
            lane = self.lane
            rec = (lane.status == RUNNING) & (k_end <= self.nsteps)
            s = np.stack(list(lane.s))[:, rec]
            self.periods[i, rec] = np.sqrt((s**2).sum(axis=0))

    def result(self) -> EngineResult:
        lane, n, dtype = self.lane, self.host.n, np.dtype(self.cfg.dtype)
        state = np.stack(list(lane.s)).astype(dtype)
        tau, part, entry = np.zeros(n), np.zeros(n), np.full(n, np.nan)
        done, w = lane.status == CONVERGED, lane.hit_w != 0
        for kind, which in (("locate", done & ~w), ("locate_w", done & w)):
            for fn, dealt, F, N in self.host.calls(kind, self.cfg, np.flatnonzero(which), self.n_dev):
                out = fn(F, N, self.host.SF, self.host.SI, (), (self.n_p,))
                state[:, dealt.idx] = out.state[:, dealt.pos]
                for dst, src in ((tau, out.tau_hit), (part, out.effort), (entry, out.entry_n2)):
                    dst[dealt.idx] = src[dealt.pos]
        return self._result(state, tau, part, entry)

    def _result(self, state, tau, part, entry) -> EngineResult:
        lane, h = self.lane, np.broadcast_to(self.h, (self.host.n,)).astype(np.float64)
        hit_k = lane.hit_k.astype(np.int64)
        status = lane.status.astype(np.int8)
        t_event = np.where(hit_k >= 0, hit_k * h + tau, np.where(hit_k == -2, 0.0, np.nan))
        steps = np.where(hit_k >= 0, hit_k + 1, np.where(hit_k == -2, 0, self.nsteps))
        return EngineResult.of(
            self.cfg.records,
            state=state.astype(np.float64),
            status=status,
            t_event=t_event,
            entry_n2=entry,
            prior_n2=lane.prior.astype(np.float64),
            n2max=lane.n2max,
            peak_u=lane.peak_u,
            peak_v=lane.peak_v,
            effort=lane.effort + part,
            periods=self.periods.astype(np.float64),
            store=self.store,
            horizon=self.nsteps * h,
            step=h.copy(),
            steps=steps.astype(np.int64),
            w_used=lane.w_used != 0,
        )


def _none(_Fo, _No, _rest, dealt: Dealt) -> np.ndarray:
    return np.zeros(len(dealt.idx), bool)
