# pyright: basic
"""The adaptive path, batched: the one place where rsjax._engine._adaptive_lane.attempt is vmapped, in
blocks of lanes that each take ATTEMPTS attempts per kernel call, and the host's loop that feeds
the kernel only the lanes still running (compacted, dealt over the devices, in one of a few fixed
capacities, so new batch sizes, tolerances or values never compile).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from .._laws import tracking_law
from .._model import State
from .._options import Options
from .._reference import PAPER, Reference, RefValues
from .._status import Status
from . import _adaptive_lane as al
from ._compile import Kernel, Layout, kernel
from ._fusion import MOF_KEY, SMALL_LOOP_KEY, multi_output_fusion, prefer_vector_width
from ._pairs import PAIRS

# attempts per lane in one kernel call: the host compacts the lanes still running between calls
ATTEMPTS = 64
# lanes per device of the kernel's one capacity (a call steps only the blocks that hold a running
# lane, so a small batch or a tail of slow lanes costs what it fills: one size, one compilation);
# blocks of BLOCK lanes take their attempts together
SIZES = (1024,)
BLOCK = 64
# attempts a lane may take before it is declared failed (it makes no progress)
MAX_ATTEMPTS = 2_000_000


@dataclasses.dataclass(frozen=True)
class AdaptiveConfig:
    """Everything static about an adaptive run (changing one compiles anew; nothing else does)."""

    pair: str = "dopri5"
    reference: Reference = PAPER
    breaks: tuple = (0.0, 0.5)
    records: bool = Options.records
    dtype: str = Options.dtype
    record_periods: int = Options.record_periods
    # attempts a lane may take before it is declared failed (no progress)
    max_attempts: int = MAX_ATTEMPTS


def _dtypes(dtype):
    """The dtypes of a lane's leaves and of its constants, from Lane's fields (al.INT_FIELDS names
    the integer ones)."""
    f = jnp.dtype(dtype)

    def of(name) -> Any:
        if name in ("s", "s_hit"):
            return State(*(f,) * 5)
        if name == "slots":
            return (f,) * al.PERIOD_SLOTS
        return jnp.dtype(al.INT_FIELDS[name]) if name in al.INT_FIELDS else f

    return al.Lane(*(of(n) for n in al.Lane._fields)), al.Const(*(f,) * len(al.Const._fields))


@functools.lru_cache(maxsize=16)
def layouts(cfg: AdaptiveConfig) -> tuple[Layout, Layout]:
    lane_dt, c_dt = _dtypes(cfg.dtype)
    every = jax.tree_util.tree_map(lambda _: True, (lane_dt, c_dt))
    return Layout((lane_dt, c_dt), every), Layout(lane_dt, every[0])


def initial(cfg: AdaptiveConfig, x0: np.ndarray, prm: dict, tf: float, atol, rtol, hcap=None) -> tuple:
    """Host lanes (numpy) for flat x0 (N, 5) and parameter arrays prm (k_u, k_v, M, T, eps)."""
    n = x0.shape[0]
    f = np.dtype(cfg.dtype)
    T = prm["T"].astype(np.float64)
    with np.errstate(over="ignore", invalid="ignore"):
        n2 = (x0**2).sum(axis=1)
        inside = n2 < prm["eps"] ** 2
    s = State(*(x0[:, i].astype(f) for i in range(5)))
    # the reference at t = 0, the same for every lane (a 0-d evaluation: one small program per
    # process, whatever the batch), and the first breakpoint after it
    r0 = [float(np.asarray(a)) for a in cfg.reference.shape(np.zeros(()))]
    M = prm["M"]
    ref0 = RefValues(*(a * sc for a, sc in zip(r0, (M, M, M * T, M * T))))
    with np.errstate(over="ignore", invalid="ignore"):
        u0, v0 = tracking_law(State(*(x0[:, i] for i in range(5))), ref0, prm["k_u"], prm["k_v"])
    u0, v0 = np.asarray(u0), np.asarray(v0)
    brk = T * min((b for b in cfg.breaks if b > 1e-12), default=1.0 + cfg.breaks[0])
    z = np.zeros(n, f)
    h0 = np.minimum(al.H_MAX * T, 1e-2 * T)
    lane = al.Lane(
        t=z.copy(),
        h=h0.astype(f),
        h_ctrl=h0.astype(f),
        s=s,
        u=u0.astype(f),
        v=v0.astype(f),
        t_brk=brk.astype(f),
        sn=z.copy(),
        cs=np.ones(n, f),
        first=np.ones(n, np.int32),
        lerr_prev=np.full(n, al.LOG_ERR_FLOOR, f),
        prior=np.full(n, np.inf, f),
        hit_t=z.copy(),
        s_hit=State(*(a.copy() for a in s)),
        depth=np.where(inside, n2, np.nan).astype(f),
        h_big=z.copy(),
        n2max=n2.astype(f),
        peak_u=z.copy(),
        peak_v=z.copy(),
        effort=z.copy(),
        slots=(z.copy(),) * al.PERIOD_SLOTS,
        status=np.where(inside, Status.CONVERGED, Status.RUNNING).astype(np.int8),
        mode=np.zeros(n, np.int32),
        n_acc=np.zeros(n, np.int32),
        n_rej=np.zeros(n, np.int32),
        n_per=np.zeros(n, np.int32),
        n_per0=np.zeros(n, np.int32),
    )
    const = al.Const(
        k_u=prm["k_u"].astype(f),
        k_v=prm["k_v"].astype(f),
        M=M.astype(f),
        T=T.astype(f),
        eps2=(prm["eps"] ** 2).astype(f),
        tf=np.full(n, tf, f),
        atol=np.broadcast_to(atol, (n,)).astype(f),
        rtol=np.broadcast_to(rtol, (n,)).astype(f),
        vmax=(0.5 * n2 * (1 + 1e-3) + 1e-300).astype(f),
        hcap=np.broadcast_to(al.H_MAX if hcap is None else hcap, (n,)).astype(f),
    )
    return lane, const


def _active(lane: al.Lane, c: al.Const):
    return (lane.status == Status.RUNNING) & (((lane.mode & al.DEPTH) != 0) | (lane.t < c.tf))


def _kernel_body(cfg: AdaptiveConfig, lane: al.Lane, c: al.Const) -> al.Lane:
    """ATTEMPTS attempts for every lane, in blocks of BLOCK lanes (the lanes to step come first, so
    only the blocks that hold one are stepped)."""
    pair = PAIRS[cfg.pair]
    step = jax.vmap(functools.partial(al.attempt, pair, cfg.reference, cfg.breaks, cfg.records))
    B = min(BLOCK, lane.status.shape[0])
    n_go = jnp.sum(_active(lane, c).astype(jnp.int32))

    def block(b, lane):
        lb, cb = jax.tree_util.tree_map(lambda a: jax.lax.dynamic_slice_in_dim(a, b * B, B), (lane, c))
        lb = jax.lax.fori_loop(0, ATTEMPTS, lambda _, x: step(x, cb), lb)
        return jax.tree_util.tree_map(
            lambda a, v: jax.lax.dynamic_update_slice_in_dim(a, v, b * B, 0), lane, lb
        )

    return jax.lax.fori_loop(0, (n_go + B - 1) // B, block, lane)


def build(kind: str, cfg: AdaptiveConfig, n_dev: int, size: int) -> Kernel:
    """Compile the adaptive kernel for cfg over n_dev devices, ``size`` lanes each."""
    mof = multi_output_fusion()
    mesh = Mesh(np.array(jax.devices()[:n_dev]), ("lanes",))
    fdtype = jnp.dtype(cfg.dtype)
    in_layout, out_layout = layouts(cfg)

    def packed(F, N):
        lane, c = in_layout.unpack(F, N, None, None)
        return (out_layout.pack_device(_kernel_body(cfg, lane, c), fdtype),)

    rows = P(None, "lanes")
    fn = jax.shard_map(packed, mesh=mesh, in_specs=(rows, rows), out_specs=((rows, rows),), check_vma=False)
    # the multi-output fusion key also carries the small-loop option through the hook
    options: dict[str, Any] = {MOF_KEY: mof, SMALL_LOOP_KEY: True} if mof else {}
    if prefer_vector_width():
        options["xla_cpu_prefer_vector_width"] = prefer_vector_width()
    sh = NamedSharding(mesh, rows)
    n = n_dev * size
    avals = [
        jax.ShapeDtypeStruct((in_layout.n_f, n), fdtype, sharding=sh),
        jax.ShapeDtypeStruct((in_layout.n_i, n), jnp.int32, sharding=sh),
    ]
    compiled = jax.jit(fn, compiler_options=options or None).trace(*avals).lower().compile()
    return _Call(compiled)


class _Call(Kernel):
    def __init__(self, compiled):
        super().__init__(compiled, False)

    def __call__(self, F, N, SF=None, SI=None, fscalars=(), iscalars=()):
        ((Fo, No),) = self.compiled(F, N)
        return np.asarray(Fo), np.asarray(No)


def size_of(lanes_per_device: int) -> int:
    return next((s for s in SIZES if lanes_per_device <= s), SIZES[-1])


def run(
    cfg: AdaptiveConfig, x0: np.ndarray, prm: dict, tf: float, atol, rtol, n_dev: int | None = None, hcap=None
):
    """The adaptive path over flat lanes; returns a dict of host arrays in input order (the keys of
    rsjax._engine.run's, for Solution, and the adaptive path's own: n_acc, n_rej, h_big)."""
    n_dev = n_dev or len(jax.devices())
    x0 = np.asarray(x0, np.float64)
    n = x0.shape[0]
    lane, const = initial(cfg, x0, prm, tf, atol, rtol, hcap)
    in_layout, out_layout = layouts(cfg)
    fdt = np.dtype(cfg.dtype)
    F, N, _, _ = in_layout.pack((lane, const), fdt)
    view_lane, view_c = in_layout.unpack(F, N, None, None, cast=False)
    pad_lane = jax.tree_util.tree_map(lambda a: a[:1].copy(), lane)
    pad_lane = pad_lane._replace(status=np.full(1, Status.CONVERGED, np.int8))
    pad_c = jax.tree_util.tree_map(lambda a: np.ones_like(a[:1]), const)
    pad_F, pad_N, _, _ = in_layout.pack((pad_lane, pad_c), fdt)
    periods = np.full((cfg.record_periods, n), np.nan, fdt)
    n_out_f, n_out_i = out_layout.n_f, out_layout.n_i
    calls = 0
    while True:
        act = np.flatnonzero(
            (view_lane.status == Status.RUNNING)
            & (((view_lane.mode & al.DEPTH) != 0) | (view_lane.t < view_c.tf))
        )
        if not act.size:
            break
        size = size_of(-(-len(act) // n_dev))
        fn = kernel("adaptive", cfg, n_dev, size, build)
        total = size * n_dev
        view_lane.n_per0[act] = view_lane.n_per[act]
        for lo in range(0, len(act), total):
            idx = act[lo : lo + total]
            i = np.arange(len(idx))
            pos = (i % n_dev) * size + i // n_dev
            Fc = np.repeat(pad_F, total, axis=1)
            Nc = np.repeat(pad_N, total, axis=1)
            Fc[:, pos] = F[:, idx]
            Nc[:, pos] = N[:, idx]
            Fo, No = fn(Fc, Nc, None, None)
            F[:n_out_f, idx] = Fo[:, pos]
            N[:n_out_i, idx] = No[:, pos]
        calls += 1
        _keep_periods(view_lane, act, periods, cfg.record_periods)
        # a lane that makes no progress for max_attempts attempts has failed
        stuck = act[(view_lane.n_acc[act] + view_lane.n_rej[act]).astype(np.int64) >= cfg.max_attempts]
        view_lane.status[stuck] = Status.FAILED
        view_lane.hit_t[stuck] = view_lane.t[stuck]
    return _result(cfg, view_lane, view_c, x0, prm, periods, tf, calls)


def _keep_periods(lane: al.Lane, act, periods, record_periods):
    new = (lane.n_per[act] - lane.n_per0[act]).astype(np.int64)
    if np.any(new > al.PERIOD_SLOTS):  # ATTEMPTS * H_MAX bounds it: a broken invariant, not input
        raise RuntimeError("adaptive path: more period boundaries in one call than slots")
    base = lane.n_per0[act].astype(np.int64)
    for j in range(al.PERIOD_SLOTS):
        m = (new > j) & (base + j < record_periods)
        periods[base[m] + j, act[m]] = lane.slots[j][act[m]]


def _result(cfg, lane: al.Lane, c: al.Const, x0, prm, periods, tf, calls) -> dict:
    n = x0.shape[0]
    status = lane.status.astype(np.int8).copy()
    converged = status == Status.CONVERGED
    started_inside = converged & (lane.n_acc == 0)
    failed = status == Status.FAILED
    hit = converged & ~started_inside
    state = np.stack(list(lane.s)).astype(np.float64)
    state[:, hit] = np.stack(list(lane.s_hit))[:, hit]
    # in the fixed-step engine's terms (Solution.from_engine): one "step" of length tf, the event
    # at tau_hit within it
    hit_k = np.where(hit | failed, 0, np.where(started_inside, -2, -1)).astype(np.int32)
    return dict(
        state=state,
        status=status,
        hit_k=hit_k,
        tau_hit=np.where(hit | failed, lane.hit_t, 0.0).astype(np.float64),
        entry_n2=np.where(converged, lane.depth, np.nan).astype(np.float64),
        prior_n2=lane.prior.astype(np.float64).copy(),
        w_used=np.zeros(n, bool),
        effort=lane.effort.astype(np.float64).copy(),
        n2max=lane.n2max.astype(np.float64).copy(),
        peak_u=lane.peak_u.astype(np.float64).copy(),
        peak_v=lane.peak_v.astype(np.float64).copy(),
        periods=periods,
        store=np.zeros((0, 5, n)),
        h=np.full(n, float(tf)),
        nsteps=np.ones(n, np.int64),
        n_acc=lane.n_acc.astype(np.int64).copy(),
        n_rej=lane.n_rej.astype(np.int64).copy(),
        h_big=lane.h_big.astype(np.float64).copy(),
        calls=calls,
    )
