"""The fast path's lane kernels: one plain fixed step per grid point, with the bounds that send a lane
to the careful path (its stiffness, and how close |x^| can come to eps between grid points), and
the bookkeeping every step shares."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from .._events import cubic_min, slope2, slope2_uv
from .._laws import tracking_law
from .._margins import WINDOW
from .._model import State, lyapunov, norm2, stiffness, vector_field
from .._reference import Reference, scale
from .._steppers import effort_increment, hermite, rk_stages
from ._config import CONVERGED, FAILED, RUNNING, Const, Lane, active as _active


def _fast_lane(tab, cfg, lane: Lane, c: Const, shapes, k, one):
    refs = [scale(sh, c.M, c.T) for sh in shapes]   # one per stage, then the step end
    active = _active(lane, c, k)
    mark = functools.partial(_barrier, one) if cfg.barriers else _identity
    new, ctrls, ks = rk_stages(tab, lane.s, refs, c.k_u, c.k_v, c.h, mark=mark)
    new = mark(new)
    careful = lane.careful
    g0, d0 = lane.g_prev, lane.d_prev
    if cfg.dip_check:
        # The fast path sees entries at the grid points only. Each step tests the step before it,
        # whose end slope is this step's first stage (exact, at no cost; the chunk's last step is
        # tested after the chunk, _last_step_careful): one that could hide a dip marks the lane
        # careful, and the careful path reruns the chunk with the in-step test. (In the lane's
        # dtype: casting these to float32 splits XLA's fusions and costs more than it saves.)
        g0, d0 = norm2(lane.s), slope2_uv(lane.s, *ctrls[0])
        # the step before is tested where the lane took it, also when this step is past the
        # lane's horizon (its last step may end mid-chunk); none is tested at a chunk's start
        took_prev = (lane.status == RUNNING) & (k - 1 < c.nsteps) & jnp.isfinite(lane.g_prev)
        careful = careful | (took_prev & _within_reach(lane.g_prev, lane.d_prev, g0, d0, c.h, c.eps2))
        g0, d0 = jnp.where(active, g0, lane.g_prev), jnp.where(active, d0, lane.d_prev)
    if cfg.stiff_check:
        # evaluated in float32 (twice the SIMD width): the bound is compared with a limit that keeps
        # a margin to RK4's stability edge (2.78), so 1e-7 relative rounding is immaterial, and an
        # overflow to inf only sends the lane to the careful path
        lam = stiffness(_f32(lane.s), _f32(refs[0]), *_f32((c.k_u, c.k_v, ctrls[0][1])))
        careful = careful | (active & (lam * _f32(c.h) > cfg.stiff_limit))
    d_effort = effort_increment(tab, ctrls, c.h) if cfg.records else None
    lane = lane._replace(careful=careful, g_prev=g0, d_prev=d0)
    return _bookkeep(cfg, lane, c, active, new, ctrls, d_effort, refs[-1], k, jnp.inf, mark=mark)


def _light_lane(tab, cfg, lane: Lane, c: Const, shapes, k):
    """The careful path's step where no lane of the sub-block needs substeps: the fast step (the
    chunk's reference table, no substep loop) with the in-step test of the careful path (_dip: the
    exact slope at the step's end, one more evaluation of the law)."""
    refs = [scale(sh, c.M, c.T) for sh in shapes]
    active = _active(lane, c, k)
    new, ctrls, ks = rk_stages(tab, lane.s, refs, c.k_u, c.k_v, c.h)
    low, _d1 = _dip(lane.s, ks[0], new, refs[-1], c, c.h)
    d_effort = effort_increment(tab, ctrls, c.h) if cfg.records else None
    out = _bookkeep(cfg, lane, c, active, new, ctrls, d_effort, refs[-1], k, low)
    return out._replace(g_prev=jnp.full_like(lane.g_prev, jnp.inf), d_prev=jnp.zeros_like(lane.d_prev))


def _last_step_careful(lane: Lane, c: Const, shape_end, k):
    """After a chunk on the fast path: whether its last step could hide a dip (see _fast_lane)."""
    s = lane.s
    u, v = tracking_law(s, scale(shape_end, c.M, c.T), c.k_u, c.k_v)
    near = _within_reach(lane.g_prev, lane.d_prev, norm2(s), slope2_uv(s, u, v), c.h, c.eps2)
    return lane.careful | (_active(lane, c, k) & near)


def _within_reach(g0, d0, g1, d1, h, eps2):
    """Whether the step holds a minimum of |x^|^2 (it falls at the start and rises at the end, the
    careful path's own test, rsjax._events.cubic_min) that the cubic Hermite through (g0, d0) and
    (g1, d1) could take below (1 + WINDOW)^2 eps^2, by a bound that needs no square root or
    division: with weights h00 + h01 = 1 and |h10|, |h11| <= 4/27,
    H(theta) >= min(g0, g1) - 4/27 h (|d0| + |d1|). A descent straight into the ball at a grid
    point holds no such minimum and stays on the fast path."""
    low = jnp.minimum(g0, g1) - (4.0 / 27.0) * h * (jnp.abs(d0) + jnp.abs(d1))
    return (d0 < 0.0) & (d1 > 0.0) & (low < eps2 * (1.0 + WINDOW) ** 2)


def _dip(s: State, f0: State, new: State, ref_end, c: Const, h):
    """The step's interior minimum of |x^|^2 (+inf where it has none), with exact end slopes (the
    end's is evaluated anew, once per step, on the careful path only). The scalar cubic of
    |x^|^2 (rsjax._events) places it; its value is |H|^2 there, H the state's cubic Hermite, the
    interpolant _locate_lane solves on, so an entry seen here is one it finds. Returns
    (minimum, slope of |x^|^2 at the end)."""
    f1 = vector_field(new, *tracking_law(new, ref_end, c.k_u, c.k_v))
    d1 = slope2(new, f1)
    exists, _low, th = cubic_min(norm2(s), slope2(s, f0), norm2(new), d1, h)
    return jnp.where(exists, norm2(hermite(s, f0, new, f1, h, th)), jnp.inf), d1


def _f32(tree):
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float32), tree)


def _identity(tree):
    return tree


def _barrier(one, tree):
    """Materialise ``tree`` once. Without XLA:CPU's multi-output fusion (see _fusion) every
    output of the step (five state components, the metrics, the flags) would recompute the whole
    step inside its own fusion. Values passed through a conditional on a traced predicate must exist
    as buffers, so everything downstream reads them instead of recomputing them."""
    return jax.lax.cond(one > 0, lambda t: t, lambda t: jax.tree_util.tree_map(jnp.zeros_like, t), tree)


def _bookkeep(cfg, lane: Lane, c: Const, active, new: State, ctrls, d_effort, ref_end, k,
              low, exhausted=False, mark=_identity):
    """Commit a step. ``low``: the lowest interior local minimum of |x^|^2 the step saw (+inf if
    none): below eps^2 it is an entry between the grid points, above it an earlier approach."""
    n2 = norm2(new)
    # ~(V <= vmax) is also true for NaN: a non-finite state fails, it is never compared as a number.
    failed = active & (~(lyapunov(new, ref_end) <= c.vmax) | exhausted)
    crossed = active & ~failed & ((n2 < c.eps2) | (low < c.eps2))
    event = mark(jnp.where(failed, 2.0, jnp.where(crossed, 1.0, 0.0)).astype(n2.dtype))
    failed, crossed = event == 2.0, event == 1.0
    commit = active & (event == 0.0)
    # A lane that crosses keeps the state from before the crossing step (the substep path then
    # moves it to the start of the crossing substep); the crossing is located inside it afterwards
    # (_locate_lane), once per lane, instead of on every step.
    s = State(*(jnp.where(commit, a, b) for a, b in zip(new, lane.s)))
    out = lane._replace(
        s=s,
        status=jnp.where(failed, FAILED, jnp.where(crossed, CONVERGED, lane.status)).astype(jnp.int8),
        hit_k=jnp.where(crossed | failed, k, lane.hit_k),
        prior=jnp.where(commit, jnp.minimum(lane.prior, low), lane.prior))
    if not cfg.records:
        return out
    u1, v1 = ctrls[0]
    return out._replace(
        n2max=jnp.where(commit, jnp.maximum(lane.n2max, n2), lane.n2max),
        peak_u=jnp.where(active, jnp.maximum(lane.peak_u, jnp.abs(u1)), lane.peak_u),
        peak_v=jnp.where(active, jnp.maximum(lane.peak_v, jnp.abs(v1)), lane.peak_v),
        effort=jnp.where(commit, lane.effort + d_effort, lane.effort),
    )


def _ref_at(ref: Reference, phase, c: Const):
    """The lane's reference values at a phase (in periods) of its own."""
    return scale(ref.shape(jnp.mod(phase, 1.0)), c.M, c.T)
