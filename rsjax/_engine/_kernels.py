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
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .._laws import tracking_law
from .._model import stiffness
from .._reference import scale
from .._steppers import TABLEAUX
from ._careful import W_FROM, _careful_lane
from ._config import RUNNING, Const, EngineConfig, Lane
from ._config import active as _active
from ._fast import _fast_lane, _light_lane, _prev_reach, _prev_step_dip, over_limit
from ._locate import _locate_lane

HELD = -1  # a status no lane ends with: the no-W careful kernel's lanes that wait for the stiff one


class Located(NamedTuple):
    """The locate kernel's output, per lane."""

    state: object  # (5, lanes): the state at the hit (the kept state where there was none)
    tau_hit: object  # the hit's time within step hit_k
    effort: object  # the effort within that step, up to the hit
    entry_n2: object  # the lowest |x^|^2 of the entering dip


def lane_axes(tree):
    """vmap axes: 0 for per-lane leaves, None for shared (0-d) ones."""
    return jax.tree_util.tree_map(lambda a: None if a.ndim == 0 else 0, tree)


def _block(tree, b0, size):
    return jax.tree_util.tree_map(
        lambda a: a if a.ndim == 0 else jax.lax.dynamic_slice_in_dim(a, b0, size, axis=a.ndim - 1), tree
    )


def _put_block(tree, blk, b0):
    return jax.tree_util.tree_map(
        lambda a, v: jax.lax.dynamic_update_slice_in_dim(a, v, b0, axis=a.ndim - 1), tree, blk
    )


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

    def block(b, carry):
        lane, store = carry
        lb, cb, sb = _block((lane, c, store), b * B, B)

        def body(i, st):
            lb, sb = st
            shapes = _row_shapes(cfg, table, i)
            lb, g1, d1 = test_prev(lb, cb, shapes[0], k0 + i)
            lb = step(lb, cb, shapes, k0 + i, one, g1, d1)
            return lb, _store_state(cfg, k0, k0 + i, lb, sb)

        # two steps per loop iteration: the loop's own cost, and the copies of the state it carries
        # (each step keeps the state before it), are paid once per pair of steps
        def pair(j, st):
            return body(2 * j + 1, body(2 * j, st))

        st = jax.lax.fori_loop(0, length // 2, pair, (lb, sb))
        lb, sb = jax.lax.cond(length % 2 == 1, lambda st: body(length - 1, st), lambda st: st, st)
        lb, _g, _d = test_prev(lb, cb, _row_shapes(cfg, table, length - 1)[-1], k0 + length)
        return _put_block((lane, store), (lb, sb), b * B)

    return jax.lax.fori_loop(0, (n_go + B - 1) // B, block, (lane, _empty_store(cfg, lane)))


def careful(cfg: EngineConfig, with_w: bool, lane: Lane, c: Const, k0, length, n_p):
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

    def sub_block(b, carry):
        lane, store, need_w_all = carry
        lb, cb, sb, wb = _block((lane, c, store, need_w_all), b * S, S)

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

        lb, sb, wb = jax.lax.fori_loop(0, length, body, (lb, sb, wb))
        return _put_block((lane, store, need_w_all), (lb, sb, wb), b * S)

    need_w0 = jnp.zeros(lane.status.shape, bool)
    return jax.lax.fori_loop(0, (n_go + S - 1) // S, sub_block, (lane, _empty_store(cfg, lane), need_w0))


def locate(cfg: EngineConfig, with_w: bool, lane: Lane, c: Const, n_p) -> Located:
    """_locate_lane for every lane (the scheduler passes the converged ones; with_w: those that
    entered in a W step)."""
    tab = TABLEAUX[cfg.method]
    n_pf = n_p.astype(jnp.dtype(cfg.dtype))
    s_hit, tau, effort, entry = jax.vmap(
        functools.partial(_locate_lane, tab, cfg, cfg.reference, with_w), in_axes=(0, lane_axes(c), None)
    )(lane, c, n_pf)
    return Located(jnp.stack(list(s_hit)), tau, effort, entry)
