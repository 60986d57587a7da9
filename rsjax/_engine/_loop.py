"""The loop on one device: lanes kept sorted with the active ones first, stepped in blocks and chunks,
with the careful path rerunning only the lanes that need it."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from .._laws import tracking_law
from .._model import norm2, stiffness
from .._reference import scale
from .._steppers import TABLEAUX
from ._careful import W_FROM, _careful_lane
from ._config import Const, EngineConfig, Lane, active as _active
from ._fast import _fast_lane, _last_step_careful, _light_lane
from ._locate import _locate_lane


# 0-d leaves are shared by every lane (EngineConfig.shared): gathers and blocks leave them alone.

def _take(tree, idx):
    return jax.tree_util.tree_map(lambda a: a if a.ndim == 0 else jnp.take(a, idx, axis=-1), tree)


def _block(tree, b0, size):
    return jax.tree_util.tree_map(
        lambda a: a if a.ndim == 0 else jax.lax.dynamic_slice_in_dim(a, b0, size, axis=a.ndim - 1), tree)


def _lane_axes(tree):
    """vmap axes: 0 for per-lane leaves, None for shared (0-d) ones."""
    return jax.tree_util.tree_map(lambda a: None if a.ndim == 0 else 0, tree)


def _put_block(tree, blk, b0):
    return jax.tree_util.tree_map(
        lambda a, v: jax.lax.dynamic_update_slice_in_dim(a, v, b0, axis=a.ndim - 1), tree, blk)


def _device_run(cfg: EngineConfig, lane: Lane, c: Const, n_p, max_steps, one):
    """The loop on one device. Lanes are kept sorted with the active ones first and processed in
    blocks of cfg.block lanes, so a chunk costs only the blocks that still hold an active lane:
    the work follows the active trajectories, and only a block's stiff lanes rerun with substeps."""
    tab = TABLEAUX[cfg.method]
    ref = cfg.reference
    n_loc = lane.status.shape[0]
    B = cfg.block
    dtype = c.h.dtype
    periods = jnp.full((cfg.record_periods, n_loc), jnp.nan, dtype)
    store = jnp.full((cfg.n_store, 5, n_loc), jnp.nan, dtype)
    ids = jnp.arange(n_loc, dtype=jnp.int32)
    n_pf = n_p.astype(dtype)
    c_axes = _lane_axes(c)
    fast = jax.vmap(functools.partial(_fast_lane, tab, cfg), in_axes=(0, c_axes, None, None, None))
    careful_w, careful_e = (jax.vmap(functools.partial(_careful_lane, tab, cfg, ref, w), in_axes=(0, c_axes, None, None, None))
                      for w in (True, False))

    light = jax.vmap(functools.partial(_light_lane, tab, cfg), in_axes=(0, c_axes, None, None))

    def stiffness_h(lane, c, shape0, k):
        """An active lane's stiffness bound times h at the step's start (0 for the others)."""
        r0 = scale(shape0, c.M, c.T)
        _u, v = tracking_law(lane.s, r0, c.k_u, c.k_v)
        return jnp.where(_active(lane, c, k), stiffness(lane.s, r0, c.k_u, c.k_v, v) * c.h, 0.0)

    stiffness_h = jax.vmap(stiffness_h, in_axes=(0, c_axes, None, None))

    def store_state(k, lane, store):
        if not cfg.store_every:
            return store
        k1, m = k + 1, cfg.store_every
        return jax.lax.cond(
            (jnp.mod(k1, m) == 0) & (k1 // m - 1 < cfg.n_store),
            lambda st: st.at[k1 // m - 1].set(jnp.stack(list(lane.s))), lambda st: st, store)

    def record_period(k_end, lane, periods):
        # chunks end on every period boundary, so |x^(kT)| is written once per chunk, not per step
        i = k_end // n_p - 1
        if not cfg.record_periods:
            return periods
        return jax.lax.cond((jnp.mod(k_end, n_p) == 0) & (i >= 0) & (i < cfg.record_periods),
                            lambda p: p.at[i].set(jnp.sqrt(norm2(lane.s))), lambda p: p, periods)

    stage_c = tab.c + (1.0,)   # the stages' reference values, then the step end's (for V)

    def shape_table(k0):
        """The reference shape at every stage of the chunk's steps, as one (chunk, stages * 4)
        array: evaluated once per chunk for all blocks, as one vectorised operation, instead of as a
        dozen scalar operations (each an XLA:CPU kernel launch) on every step of every block."""
        jf = jnp.mod(k0 + jnp.arange(cfg.chunk, dtype=jnp.int32), n_p).astype(dtype)
        cols = [jnp.broadcast_to(v, jf.shape)
                for cq in stage_c for v in ref.shape(jnp.mod((jf + cq) / n_pf, 1.0))]
        return jnp.stack(cols, axis=1)

    def chunk(k0, length, lane, cb, periods, store, table):
        def fast_body(i, carry):
            lane, store = carry
            k = k0 + i
            row = jax.lax.dynamic_index_in_dim(table, i, axis=0, keepdims=False)
            shapes = [tuple(row[4 * q + m] for m in range(4)) for q in range(len(stage_c))]
            lane = fast(lane, cb, shapes, k, one)
            return lane, store_state(k, lane, store)

        def careful_steps(lane, c_sub, store):
            def body(i, carry):
                lane, store = carry
                k = k0 + i
                args = (c_sub, jnp.mod(k, n_p).astype(dtype), n_pf, k)
                row = jax.lax.dynamic_index_in_dim(table, i, axis=0, keepdims=False)
                shapes = [tuple(row[4 * q + m] for m in range(4)) for q in range(len(stage_c))]
                # Most careful sub-blocks are there for an approach to the ball, not for stiffness.
                # Each lane's step follows from its own stiffness at the step's start (the fast
                # path's own test), never from its neighbours', so bits do not depend on how lanes
                # are grouped: the fast step plus the in-step test where it needs no substeps,
                # explicit substeps where it does, and the W step's path where it is stiff enough.
                # Each of the two substep paths runs only where some lane of the sub-block needs it.
                lam_h = stiffness_h(lane, c_sub, shapes[0], k)
                need_w = lam_h > W_FROM * cfg.stiff_limit
                need_sub = (lam_h > cfg.stiff_limit) & ~need_w
                out = light(lane, c_sub, shapes, k)

                def merge(out, mask, path):
                    def run(o):
                        return jax.tree_util.tree_map(lambda a, b: jnp.where(mask, b, a), o, path(lane, *args))
                    return jax.lax.cond(jnp.any(mask), run, lambda o: o, out)

                lane = merge(merge(out, need_sub, careful_e), need_w, careful_w)
                return lane, store_state(k, lane, store)
            return jax.lax.fori_loop(0, length, body, (lane, store))

        # the previous chunk tested its own last step: this one starts with no step before it
        lane = lane._replace(careful=jnp.zeros_like(lane.careful), g_prev=jnp.full_like(lane.g_prev, jnp.inf),
                             d_prev=jnp.zeros_like(lane.d_prev))
        if cfg.dtype == "float32" and cfg.chunk % 2 == 0:
            # Two steps per loop iteration where a step is cheap enough for the loop's own cost to
            # show (float32; float64 gains nothing measurable and would only compile longer).
            # n_p and the chunk are even, so every chunk's length is even.
            def two(i, carry):
                return fast_body(2 * i + 1, fast_body(2 * i, carry))
            fast_lane, fast_store = jax.lax.fori_loop(0, length // 2, two, (lane, store))
        else:
            fast_lane, fast_store = jax.lax.fori_loop(0, length, fast_body, (lane, store))
        last = jax.lax.dynamic_index_in_dim(table, length - 1, axis=0, keepdims=False)
        shape_end = tuple(last[4 * (len(stage_c) - 1) + m] for m in range(4))
        if cfg.dip_check:
            fast_lane = fast_lane._replace(careful=jax.vmap(_last_step_careful, in_axes=(0, c_axes, None, None))(
                fast_lane, cb, shape_end, k0 + length - 1))
        # Lanes are independent: one whose bound never passed the limit keeps its fast result. Only
        # the stiff ones rerun from the chunk start, gathered into sub-blocks of S lanes, so the
        # substeps (as many as the stiffest lane needs) cost S lanes each, not the whole block.
        careful = fast_lane.careful
        S = min(cfg.careful_block, B)

        def redo_careful(carry):
            order = jnp.argsort(~careful, stable=True)
            # where each lane sits in ``order``: merging back is then a gather, not a scatter
            # (XLA:CPU's multi-output fusion cannot emit sibling scatters)
            pos = jnp.argsort(order)
            back = jnp.mod(pos, S)      # and where in its sub-block

            def redo(i, carry):
                acc_lane, acc_store = carry
                idx = jax.lax.dynamic_slice_in_dim(order, i * S, S)
                sub_lane, sub_c, sub_store = _take((lane, cb, store), idx)
                sub_lane, sub_store = careful_steps(sub_lane, sub_c, sub_store)
                mine = careful & (pos // S == i)
                return jax.tree_util.tree_map(lambda a, v: jnp.where(mine, jnp.take(v, back, axis=-1), a),
                                              (acc_lane, acc_store), (sub_lane, sub_store))

            n_sub = (jnp.sum(careful.astype(jnp.int32)) + S - 1) // S
            return jax.lax.fori_loop(0, n_sub, redo, carry)

        # most chunks have no stiff lane: they skip the sorting too
        lane, store = jax.lax.cond(jnp.any(careful), redo_careful, lambda carry: carry, (fast_lane, fast_store))
        return lane, record_period(k0 + length, lane, periods), store

    def cond(carry):
        k, lane, c, *_ = carry
        return (k < max_steps) & jnp.any(_active(lane, c, k))

    def body(carry):
        k0, lane, c, ids, periods, store = carry
        act = _active(lane, c, k0)
        n_act = jnp.sum(act.astype(jnp.int32))
        n_blocks = (n_act + B - 1) // B
        # compact when the active lanes no longer fill the leading blocks
        prefix_full = jnp.all(act | (jnp.arange(n_loc) >= n_act))

        def compact(args):
            return _take(args, jnp.argsort(~act, stable=True))

        lane, c, ids, periods, store = jax.lax.cond(
            prefix_full, lambda a: a, compact, (lane, c, ids, periods, store))

        length = jnp.minimum(cfg.chunk, n_p - jnp.mod(k0, n_p))
        table = shape_table(k0)

        def block_body(b, carry):
            lane, periods, store = carry
            b0 = b * B
            lb, cb, pb, sb = _block((lane, c, periods, store), b0, B)
            lb, pb, sb = chunk(k0, length, lb, cb, pb, sb, table)
            return _put_block((lane, periods, store), (lb, pb, sb), b0)

        lane, periods, store = jax.lax.fori_loop(0, n_blocks, block_body, (lane, periods, store))
        return (k0 + length, lane, c, ids, periods, store)

    k_end, lane, c, ids, periods, store = jax.lax.while_loop(
        cond, body, (jnp.zeros((), jnp.int32), lane, c, ids, periods, store))
    s_hit, tau_hit, effort_part, entry_n2 = jax.vmap(
        functools.partial(_locate_lane, tab, cfg, ref), in_axes=(0, c_axes, None))(lane, c, n_pf)
    return dict(
        state=jnp.stack(list(s_hit)), status=lane.status, hit_k=lane.hit_k, tau_hit=tau_hit,
        entry_n2=entry_n2, prior_n2=lane.prior, w_used=lane.w_used,
        effort=lane.effort + effort_part, n2max=lane.n2max, peak_u=lane.peak_u,
        peak_v=lane.peak_v, periods=periods, store=store, ids=ids,
    )

