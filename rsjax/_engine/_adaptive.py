"""The adaptive path's stepper: rsjax._engine._adaptive_lane.attempt vmapped in one place, in blocks
of lanes that take ROUNDS rounds of ATTEMPTS attempts per kernel call (the kernel compacts the lanes
still running before each round), and its host side (the driver feeds the kernel only the lanes
still running, compacted, in one fixed capacity, so new batch sizes, tolerances or values never
compile)."""

from __future__ import annotations

import functools
import re

import jax
import jax.numpy as jnp
import numpy as np

from .._laws import tracking_law
from .._model import State
from .._params import Params
from .._reference import Reference, RefValues
from .._status import Status
from . import _adaptive_lane as al
from ._compile import KernelSpec, register
from ._config import EngineConfig
from ._drive import HostLanes, pad_of
from ._layout import Layout, blocks, dtypes_of, initial_of, start_of
from ._pairs import PAIRS
from ._result import EngineResult

# attempts per lane in one round, and rounds per kernel call: between rounds the kernel compacts the
# lanes still running to the front itself (a stable sort of one device's lanes, then gathers), so a
# block of lanes that finished stops costing attempts, and the host's work between calls (dealing,
# copying the lanes in and out) is paid once per ROUNDS rounds
ATTEMPTS = 64
ROUNDS = 4
# the period boundaries one call can cross per lane, each recorded in a slot of the lane: at most
# ROUNDS * ATTEMPTS * H_MAX + 1, and one more for a longest step an ulp above H_MAX T
PERIOD_SLOTS = int(ROUNDS * ATTEMPTS * al.H_MAX) + 2
# lanes per device of the kernel's one capacity (a call steps only the blocks that hold a running
# lane, so a small batch or a tail of slow lanes costs what it fills: one size, one compilation);
# blocks of BLOCK lanes take their attempts together
SIZE = 1024
BLOCK = 64


@functools.lru_cache(maxsize=8)
def layouts(cfg: EngineConfig) -> tuple[Layout, Layout]:
    lane_dt = dtypes_of(al.Lane, cfg.dtype, PERIOD_SLOTS)
    c_dt = dtypes_of(al.Const, cfg.dtype)
    every = jax.tree_util.tree_map(lambda _: True, (lane_dt, c_dt))
    return Layout((lane_dt, c_dt), every), Layout(lane_dt, every[0])


def key_of(cfg: EngineConfig) -> EngineConfig:
    """The configuration with the fields the pair does not read at their defaults: they compile
    nothing (one program for every dt-only setting)."""
    keep = ("pair", "reference", "records", "dtype", "record_periods", "max_attempts", "v_rtol")
    return EngineConfig(stepper="pair", **{f: getattr(cfg, f) for f in keep})


def _running(lane: al.Lane, c: al.Const):
    """The lanes still running (numpy on the host, traced in the kernel): the one test."""
    return (lane.status == Status.RUNNING) & (((lane.mode & al.DEPTH) != 0) | (lane.t < c.tf))


def _take(tree, perm):
    """Every per-lane leaf of ``tree`` gathered at ``perm`` (a permutation, always in bounds: "clip"
    needs no select for the out-of-bounds lanes that "fill" would write)."""

    def one(a):
        return a if a.ndim == 0 else jnp.take(a, perm, axis=a.ndim - 1, mode="clip")

    return jax.tree_util.tree_map(one, tree)


def _kernel(cfg: EngineConfig, lane: al.Lane, c: al.Const) -> tuple[al.Lane]:
    """ROUNDS rounds of ATTEMPTS attempts for every lane, in blocks of BLOCK lanes, the lanes still
    running compacted to the front before each round (gathers only: the engine has no scatters);
    the lanes come back in the order they came in."""
    step = jax.vmap(
        functools.partial(
            al.attempt, PAIRS[cfg.pair], cfg.reference, tuple(cfg.reference.breaks), cfg.records
        )
    )
    size = min(BLOCK, lane.status.shape[0])

    def body(lb, cb):
        return jax.lax.fori_loop(0, ATTEMPTS, lambda _, x: step(x, cb), lb)

    def one_round(_, carry):
        lane, c, order = carry
        go = _running(lane, c)
        perm = jnp.argsort(~go, stable=True)
        lane, c, order = _take((lane, c, order), perm)
        return blocks(body, lane, c, jnp.sum(go.astype(jnp.int32)), size), c, order

    order0 = jnp.arange(lane.status.shape[0], dtype=jnp.int32)
    lane, _c, order = jax.lax.fori_loop(0, ROUNDS, one_round, (lane, c, order0))
    return (_take(lane, jnp.argsort(order)),)


register("adaptive", KernelSpec(_kernel, layouts, lambda cfg, lanes: SIZE))


def attempt_ops(pair: str, ref: Reference, records: bool = False) -> int:
    """How many StableHLO operations one lane's attempt lowers to, each private function counted at
    every call of it (rsjax bench reports it: the cost of an attempt before XLA fuses it)."""
    with jax.enable_x64(True):
        lane_dt, c_dt = dtypes_of(al.Lane, "float64", PERIOD_SLOTS), dtypes_of(al.Const, "float64")
        avals = jax.tree_util.tree_map(lambda d: jax.ShapeDtypeStruct((), d), (lane_dt, c_dt))
        fn = functools.partial(al.attempt, PAIRS[pair], ref, tuple(ref.breaks), records)
        text = jax.jit(fn).lower(*avals).as_text()
    ops: dict[str, int] = {}
    calls: dict[str, list[str]] = {}
    name = ""
    for line in text.splitlines():
        head = re.search(r"func\.func (?:public |private )?@([\w.$-]+)\(", line)
        if head:
            name = head.group(1)
            ops[name], calls[name] = 0, []
        elif name:
            ops[name] += " = stablehlo." in line
            calls[name] += re.findall(r"call @([\w.$-]+)\(", line)

    @functools.cache
    def total(f: str) -> int:
        return ops[f] + sum(total(g) for g in calls[f])

    return total("main")


@functools.cache
def start_shape(ref: Reference) -> tuple[float, ...]:
    """The reference's shape at phase 0 (its few small programs built once per process)."""
    with jax.enable_x64(True):
        return tuple(float(np.asarray(a)) for a in ref.shape(np.zeros(())))


def _initial(cfg: EngineConfig, x0: np.ndarray, prm: Params, tf: float, atol, rtol, hcap) -> tuple:
    """Host lanes (numpy) for flat x0 (N, 5) and parameter arrays prm (k_u, k_v, M, T, eps)."""
    n, T, M = x0.shape[0], prm.T.astype(np.float64), prm.M
    start = start_of(x0, prm.eps)
    # the reference at t = 0, the same for every lane, and the first breakpoint after it
    r0 = start_shape(cfg.reference)
    ref0 = RefValues(*(a * sc for a, sc in zip(r0, (M, M, M * T, M * T))))
    with np.errstate(over="ignore", invalid="ignore"):
        u0, v0 = tracking_law(State(*(x0[:, i] for i in range(5))), ref0, prm.k_u, prm.k_v)
    breaks = cfg.reference.breaks
    brk = T * min((b for b in breaks if b > 1e-12), default=1.0 + breaks[0])
    h0 = np.minimum(al.H_MAX * T, 1e-2 * T)
    given = dict(h=h0, h_ctrl=h0, u=np.asarray(u0), v=np.asarray(v0), t_brk=brk)
    lane = initial_of(al.Lane, start, cfg.dtype, given, slots=PERIOD_SLOTS)
    values = dict(
        k_u=prm.k_u,
        k_v=prm.k_v,
        M=M,
        T=T,
        eps2=prm.eps**2,
        tf=np.full(n, tf),
        atol=atol,
        rtol=rtol,
        vmax=0.5 * start.n2 * (1 + cfg.v_rtol) + 1e-300,
        hcap=al.H_MAX if hcap is None else hcap,
    )
    return lane, initial_of(al.Const, start, cfg.dtype, values)


class PairRun:
    """One run of flat host lanes through the adaptive kernel (a Stepper)."""

    def __init__(self, cfg: EngineConfig, x0, prm: Params, tf: float, atol, rtol, n_dev: int, hcap=None):
        self.cfg, self.n_dev, self.tf = key_of(cfg), n_dev, float(tf)
        lane, const = _initial(self.cfg, x0, prm, tf, atol, rtol, hcap)
        pad = pad_of(lane, const, status=Status.CONVERGED)
        self.host = HostLanes(layouts(self.cfg), lane, const, pad, self.cfg.dtype)
        self.periods = np.full((self.cfg.record_periods, self.host.n), np.nan, np.float64)

    @property
    def lane(self) -> al.Lane:
        return self.host.lane

    def running(self) -> np.ndarray:
        return np.flatnonzero(_running(self.host.lane, self.host.c))

    def advance(self, idx: np.ndarray) -> None:
        lane, host = self.lane, self.host
        lane.n_per0[idx] = lane.n_per[idx]
        for fn, dealt, F, N in host.calls("adaptive", self.cfg, idx, self.n_dev):
            Fo, No = fn(F, N, host.SF, host.SI)
            host.put(Fo, No, dealt)
        self._keep_periods(idx)
        # a lane that makes no progress for max_attempts attempts has failed
        stuck = idx[(lane.n_acc[idx] + lane.n_rej[idx]).astype(np.int64) >= self.cfg.max_attempts]
        lane.status[stuck] = Status.FAILED
        lane.hit_t[stuck] = lane.t[stuck]

    def _keep_periods(self, act: np.ndarray) -> None:
        lane = self.lane
        new = (lane.n_per[act] - lane.n_per0[act]).astype(np.int64)
        if np.any(new > PERIOD_SLOTS):  # ROUNDS * ATTEMPTS * H_MAX bounds it: a broken invariant
            raise RuntimeError("adaptive path: more period boundaries in one call than slots")
        base = lane.n_per0[act].astype(np.int64)
        for j in range(PERIOD_SLOTS):
            m = (new > j) & (base + j < self.cfg.record_periods)
            self.periods[base[m] + j, act[m]] = lane.slots[j][act[m]]

    def result(self) -> EngineResult:
        lane, n = self.lane, self.host.n
        status = lane.status.astype(np.int8).copy()
        converged = status == Status.CONVERGED
        inside0 = converged & (lane.n_acc == 0)
        hit = converged & ~inside0
        failed = status == Status.FAILED
        state = np.stack(list(lane.s)).astype(np.float64)
        state[:, hit] = np.stack(list(lane.s_hit))[:, hit]
        t_event = np.where(hit | failed, lane.hit_t, np.where(inside0, 0.0, np.nan)).astype(np.float64)
        return EngineResult.of(
            self.cfg.records,
            state=state,
            status=status,
            t_event=t_event,
            entry_n2=np.where(converged, lane.depth, np.nan).astype(np.float64),
            prior_n2=lane.prior.astype(np.float64),
            n2max=lane.n2max,
            peak_u=lane.peak_u,
            peak_v=lane.peak_v,
            effort=lane.effort,
            periods=self.periods,
            store=np.zeros((0, 5, n)),
            horizon=np.full(n, self.tf),
            step=lane.h_big.astype(np.float64),
            steps=lane.n_acc.astype(np.int64),
        )
