"""The engine's three kernels, each the loop of ONE device over a fixed-capacity set of lanes that the
host scheduler (rsjax._engine._schedule) filled with the lanes that need it:

- ``fast``: the plain fixed step over one segment of steps, with only the cheap per-step flags (the
  stiffness bound, the in-step dip prefilter, the V check) and the accumulated metrics. A lane that
  raises a flag is frozen for the rest of the segment and marked ``careful``: the scheduler reruns
  its segment on the careful kernel.
- ``careful``: the same segment with the in-step test of every step, explicit substeps where the
  stiffness bound passes the limit, and, in its ``stiff`` variant, Rosenbrock-W steps where the
  bound is large (rsjax._rosenbrock). The variant without W steps freezes and marks a lane that
  would need one (``need_w``); the scheduler moves it to the stiff variant. Each lane's step
  follows from its own stiffness, never from its neighbours', so a lane gets the same bits in
  either variant.
- ``locate``: where inside its entering step (or substep) each converged lane entered the ball.

Lanes arrive compacted (the ones to step first), so a kernel steps only the blocks that hold one:
its cost follows the work, not its capacity. Every kernel takes one of a few fixed capacities of
lanes (rsjax._engine._compile), so each compiles once per configuration and capacity, whatever the
batch.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .._laws import tracking_law
from .._model import stiffness
from .._reference import scale
from .._steppers import TABLEAUX
from .._types import Real
from ._careful import W_FROM, _careful_lane
from ._compile import KernelSpec, register
from ._config import RUNNING, SHARED, Const, EngineConfig, Lane
from ._config import active as _active
from ._fast import _fast_lane, _light_lane, _prev_reach, _prev_step_dip, over_limit
from ._layout import Layout, blocks, dtypes_of, lane_axes
from ._locate import _locate_lane

HELD = -1  # a status no lane ends with: the no-W careful kernel's lanes that wait for the stiff one


class Located(NamedTuple):
    """The locate kernel's output, per lane."""

    state: Real  # (5, lanes): the state at the hit (the kept state where there was none)
    tau_hit: Real  # the hit's time within step hit_k
    effort: Real  # the effort within that step, up to the hit
    entry_n2: Real  # the lowest |x^|^2 of the entering dip


def stiffness_h(lane: Lane, c: Const, shape0, k):
    """An active lane's stiffness bound times its step at the step's start (0 for the others): the
    one test, against cfg.stiff_limit, that sends a step to substeps or W steps."""
    r0 = scale(shape0, c.M, c.T)
    _u, v = tracking_law(lane.s, r0, c.k_u, c.k_v)
    return jnp.where(_active(lane, c, k), stiffness(lane.s, r0, c.k_u, c.k_v, v) * c.h, 0.0)


def stage_phases(cfg: EngineConfig) -> tuple:
    """The fractions of a step at which the step needs the reference: its stages', then its end's."""
    return TABLEAUX[cfg.method].c + (1.0,)


def shape_table(cfg: EngineConfig, k0, n_p):
    """The reference shape at every stage of the segment's steps, as one (segment, stages * 4) array:
    evaluated once per segment for all lanes, as one vectorised operation, instead of as a dozen
    scalar operations (each an XLA:CPU kernel launch) on every step."""
    dtype = jnp.dtype(cfg.dtype)
    jf = jnp.mod(k0 + jnp.arange(cfg.segment, dtype=jnp.int32), n_p).astype(dtype)
    n_pf = n_p.astype(dtype)
    cols = [
        jnp.broadcast_to(v, jf.shape)
        for cq in stage_phases(cfg)
        for v in cfg.reference.shape(jnp.mod((jf + cq) / n_pf, 1.0))
    ]
    return jnp.stack(cols, axis=1)


def _row_shapes(cfg, table, i):
    row = jax.lax.dynamic_index_in_dim(table, i, axis=0, keepdims=False)
    return [tuple(row[4 * q + m] for m in range(4)) for q in range(len(stage_phases(cfg)))]


def store_slots(cfg: EngineConfig) -> int:
    """Stored states a segment can hold per lane (0 where nothing is stored)."""
    return cfg.segment // cfg.store_every + 2 if cfg.store_every else 0


def _store_state(cfg, k0, k, lane, store):
    """Keep the state after step k where (k + 1) is a multiple of store_every, at its index within
    the segment's buffer (the scheduler places it in the whole run's)."""
    if not cfg.store_every:
        return store
    m = cfg.store_every
    first = (k0 + m) // m - 1
    k1 = k + 1
    return jax.lax.cond(
        jnp.mod(k1, m) == 0,
        lambda st: st.at[k1 // m - 1 - first].set(jnp.stack(list(lane.s))),
        lambda st: st,
        store,
    )


def _empty_store(cfg, lane):
    return jnp.full((store_slots(cfg), 5, lane.status.shape[0]), jnp.nan, lane.s.x.dtype)


def fast(cfg: EngineConfig, lane: Lane, c: Const, k0, length, n_p, one):
    """``length`` plain steps from step k0 for the lanes to step, in blocks of cfg.block lanes, each
    block running the whole segment (its state stays in cache). Before each step, and after the
    last, the step before is tested for a dip into the ball between its grid points: by a cheap
    bound on every lane, and exactly, in the blocks where the bound lets some lane through.
    Returns (lane, stored states)."""
    tab = TABLEAUX[cfg.method]
    B = min(cfg.block, lane.status.shape[0])
    table = shape_table(cfg, k0, n_p)
    c_axes = lane_axes(c)
    step = jax.vmap(functools.partial(_fast_lane, tab, cfg), in_axes=(0, c_axes, None, None, None, 0, 0))
    reach_of = jax.vmap(_prev_reach, in_axes=(0, c_axes, None, None))
    dip = jax.vmap(functools.partial(_prev_step_dip, cfg), in_axes=(0, c_axes, 0, 0, 0, None))
    n_go = jnp.sum(_active(lane, c, k0).astype(jnp.int32))

    def test_prev(lb, cb, shape0, k):
        """The test of step k - 1 at the start of step k: (lane, |x^|^2 and slope there)."""
        if not cfg.dip_check:  # nothing to test, and no slope to keep for the next step's test
            return lb, lb.g_prev, lb.d_prev
        g1, d1, reach = reach_of(lb, cb, shape0, k)
        lb = jax.lax.cond(jnp.any(reach), lambda lb: dip(lb, cb, g1, d1, reach, k), lambda lb: lb, lb)
        return lb, g1, d1

    def segment(carry, cb):
        lb, sb = carry

        def body(i, st):
            lb, sb = st
            shapes = _row_shapes(cfg, table, i)
            lb, g1, d1 = test_prev(lb, cb, shapes[0], k0 + i)
            lb = step(lb, cb, shapes, k0 + i, one, g1, d1)
            return lb, _store_state(cfg, k0, k0 + i, lb, sb)

        # two steps per loop iteration: the loop's own cost, and the copies of the state it carries
        # (each step keeps the state before it), are paid once per pair of steps; a segment's
        # length is even (the driver's segments end on period boundaries of an even grid), so no
        # third copy of the step handles an odd one
        def pair(j, st):
            return body(2 * j + 1, body(2 * j, st))

        lb, sb = jax.lax.fori_loop(0, length // 2, pair, (lb, sb))
        lb, _g, _d = test_prev(lb, cb, _row_shapes(cfg, table, length - 1)[-1], k0 + length)
        return lb, sb

    return blocks(segment, (lane, _empty_store(cfg, lane)), c, n_go, B)


def _careful_kernel(with_w: bool, cfg: EngineConfig, lane: Lane, c: Const, k0, length, n_p):
    """The segment on the careful path, in sub-blocks of cfg.careful_block lanes (a sub-block takes
    as many substeps as its stiffest lane needs). Returns (lane, stored states, need_w): need_w marks
    the lanes that the variant without W steps froze because a step of theirs needs one."""
    tab = TABLEAUX[cfg.method]
    S = cfg.careful_block
    dtype = jnp.dtype(cfg.dtype)
    table = shape_table(cfg, k0, n_p)
    c_axes = lane_axes(c)
    n_pf = n_p.astype(dtype)
    light = jax.vmap(functools.partial(_light_lane, tab, cfg), in_axes=(0, c_axes, None, None))
    sub_e, sub_w = (
        jax.vmap(
            functools.partial(_careful_lane, tab, cfg, cfg.reference, w),
            in_axes=(0, c_axes, None, None, None),
        )
        for w in (False, True)
    )
    lam_h_of = jax.vmap(stiffness_h, in_axes=(0, c_axes, None, None))
    n_go = jnp.sum(_active(lane, c, k0).astype(jnp.int32))

    def sub_block(carry, cb):
        lb, sb, wb = carry

        def body(i, st):
            lb, sb, wb = st
            k = k0 + i
            shapes = _row_shapes(cfg, table, i)
            if not with_w:  # a lane frozen for a W step is not stepped (held off as "not running")
                lb = lb._replace(status=jnp.where(wb, jnp.int8(HELD), lb.status))
            lam_h = lam_h_of(lb, cb, shapes[0], k)
            need_w = over_limit(lam_h, 1.0, W_FROM * cfg.stiff_limit)
            need_sub = over_limit(lam_h, 1.0, cfg.stiff_limit) & ~need_w
            out = light(lb, cb, shapes, k)
            args = (cb, jnp.mod(k, n_p).astype(dtype), n_pf, k)

            def merge(out, mask, path):
                def run(o):
                    return jax.tree_util.tree_map(lambda a, v: jnp.where(mask, v, a), o, path(lb, *args))

                return jax.lax.cond(jnp.any(mask), run, lambda o: o, out)

            out = merge(out, need_sub, sub_e)
            if with_w:
                out = merge(out, need_w, sub_w)
            else:
                wb = wb | need_w
                out = jax.tree_util.tree_map(lambda a, v: jnp.where(wb, v, a), out, lb)
                out = out._replace(status=jnp.where(wb, jnp.int8(RUNNING), out.status))
            return out, _store_state(cfg, k0, k, out, sb), wb

        return jax.lax.fori_loop(0, length, body, (lb, sb, wb))

    need_w0 = jnp.zeros(lane.status.shape, bool)
    return blocks(sub_block, (lane, _empty_store(cfg, lane), need_w0), c, n_go, S)


def _locate_kernel(with_w: bool, cfg: EngineConfig, lane: Lane, c: Const, n_p) -> Located:
    """_locate_lane for every lane (the scheduler passes the converged ones; with_w: those that
    entered in a W step)."""
    tab = TABLEAUX[cfg.method]
    n_pf = n_p.astype(jnp.dtype(cfg.dtype))
    s_hit, tau, effort, entry = jax.vmap(
        functools.partial(_locate_lane, tab, cfg, cfg.reference, with_w), in_axes=(0, lane_axes(c), None)
    )(lane, c, n_pf)
    return Located(jnp.stack(list(s_hit)), tau, effort, entry)


FAST_SIZES = (128, 512, 4096)
STORING_SIZE = 128
CAREFUL_SIZE = 256
LOCATE_SIZE = 256


def _fast_size(cfg: EngineConfig, lanes: int | None) -> int:
    """The smallest of the fast kernel's sizes that holds ``lanes`` lanes per device: a small batch,
    or the last lanes of a large one, move and step no more than they fill (a block steps all its
    lanes every step, so its blocks are no larger than its size). A kernel that keeps stored
    states holds them for every lane of a segment, so it has one small size."""
    if cfg.store_every:
        return STORING_SIZE
    return next((s for s in FAST_SIZES if lanes is not None and lanes <= s), FAST_SIZES[-1])


def layouts(cfg: EngineConfig) -> tuple[Layout, Layout]:
    """(the kernels' input layout of (lane, const), the output layout of a lane): the rows of a lane
    come first in both, so a kernel's output rows are the first rows of its input."""
    return _layouts(cfg.dtype, cfg.shared)


@functools.lru_cache(maxsize=8)
def _layouts(dtype: str, shared: bool) -> tuple[Layout, Layout]:
    lane_dt, c_dt = dtypes_of(Lane, dtype), dtypes_of(Const, dtype)
    every = jax.tree_util.tree_map(lambda _: True, lane_dt)
    c_per_lane = Const(*(not (shared and f in SHARED) for f in Const._fields))
    return Layout((lane_dt, c_dt), (every, c_per_lane)), Layout(lane_dt, every)


def _located_specs(rows, lanes) -> Located:
    return Located(rows, lanes, lanes, lanes)


def _fixed(size: int) -> Callable[[EngineConfig, int | None], int]:
    return lambda cfg, lanes: size


register("fast", KernelSpec(fast, layouts, _fast_size, f_sc=1, i_sc=3, store=True))
for _kind, _w in (("careful", False), ("stiff", True)):
    register(
        _kind,
        KernelSpec(
            functools.partial(_careful_kernel, _w),
            layouts,
            _fixed(CAREFUL_SIZE),
            i_sc=3,
            store=True,
            extras=1,
        ),
    )
for _kind, _w in (("locate", False), ("locate_w", True)):
    register(
        _kind,
        KernelSpec(
            functools.partial(_locate_kernel, _w),
            layouts,
            _fixed(LOCATE_SIZE),
            i_sc=1,
            located=_located_specs,
            light=True,
        ),
    )
