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
from ._config import CONVERGED, FAILED, RUNNING, Const, Lane
from ._config import active as _active


def _fast_lane(tab, cfg, lane: Lane, c: Const, shapes, k, one, g0, d0):
    """One plain step k. (g0, d0): |x^|^2 and its slope at the step's start (_prev_reach), kept for
    the test of this step by the next one."""
    refs = [scale(sh, c.M, c.T) for sh in shapes]  # one per stage, then the step end
    mark = functools.partial(_barrier, one) if cfg.barriers else _identity
    new, ctrls, ks = rk_stages(tab, lane.s, refs, c.k_u, c.k_v, c.h, mark=mark)
    new = mark(new)
    # a lane flagged careful is frozen: the careful kernel reruns its segment
    active = _active(lane, c, k) & ~lane.careful
    careful = lane.careful
    if cfg.dip_check:
        g0, d0 = jnp.where(active, g0, lane.g_prev), jnp.where(active, d0, lane.d_prev)
    else:
        g0, d0 = lane.g_prev, lane.d_prev
    if cfg.stiff_check:
        # evaluated in float32 (twice the SIMD width): the bound is compared with a limit that keeps
        # a margin to RK4's stability edge (2.78), so 1e-7 relative rounding is immaterial, and an
        # overflow to inf only sends the lane to the careful path
        lam = stiffness(_f32(lane.s), _f32(refs[0]), *_f32((c.k_u, c.k_v, ctrls[0][1])))
        careful = careful | (active & over_limit(lam, _f32(c.h), cfg.stiff_limit))
    d_effort = effort_increment(tab, ctrls, c.h) if cfg.records else None
    # where a lane's next step finds that this one dipped into the ball, it comes back here
    lane = lane._replace(
        careful=careful,
        g_prev=g0,
        d_prev=d0,
        s_prev=lane.s,
        effort_prev=lane.effort if cfg.records else lane.effort_prev,
    )
    return _bookkeep(cfg, lane, c, active, new, ctrls, d_effort, refs[-1], k, jnp.inf, mark=mark)


def _prev_reach(lane: Lane, c: Const, shape0, k):
    """At the start of step k: |x^|^2 and its slope (the end values of step k - 1, exact), and
    whether step k - 1, which the lane took, could hide a minimum of |x^| within WINDOW of eps
    (_within_reach: a bound that costs no square root or division)."""
    u, v = tracking_law(lane.s, scale(shape0, c.M, c.T), c.k_u, c.k_v)
    g1, d1 = norm2(lane.s), slope2_uv(lane.s, u, v)
    took = (lane.status == RUNNING) & (k - 1 < c.nsteps) & jnp.isfinite(lane.g_prev)
    return g1, d1, took & _within_reach(lane.g_prev, lane.d_prev, g1, d1, c.h, c.eps2)


def over_limit(lam, h, limit):
    """Whether a stiffness bound lam times the step h passes the limit: the one test that sends a
    step from the plain step to substeps (and, W_FROM times past it, to W steps)."""
    return lam * h > limit


def _prev_step_dip(cfg, lane: Lane, c: Const, g1, d1, reach, k):
    """The in-step test of step k - 1 where _prev_reach could not rule a dip out: the minimum of the
    cubic Hermite of |x^|^2 inside the step (rsjax._events.cubic_min). Below eps^2, the lane
    entered the ball inside that step: it goes back to the step's start (s_prev), converged in
    step k - 1, for _locate_lane to find the entry. Within WINDOW above, it was an approach: the
    closest one is kept (prior)."""
    exists, low, _th = cubic_min(lane.g_prev, lane.d_prev, g1, d1, c.h)
    seen = reach & exists & (low < c.eps2 * (1.0 + WINDOW) ** 2)
    entered = seen & (low < c.eps2)
    out = lane._replace(
        s=State(*(jnp.where(entered, a, b) for a, b in zip(lane.s_prev, lane.s))),
        status=jnp.where(entered, CONVERGED, lane.status).astype(jnp.int8),
        hit_k=jnp.where(entered, k - 1, lane.hit_k),
        prior=jnp.where(seen & ~entered, jnp.minimum(lane.prior, low), lane.prior),
    )
    if cfg.records:
        out = out._replace(effort=jnp.where(entered, lane.effort_prev, lane.effort))
    return out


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


def _bookkeep(
    cfg,
    lane: Lane,
    c: Const,
    active,
    new: State,
    ctrls,
    d_effort,
    ref_end,
    k,
    low,
    exhausted=False,
    mark=_identity,
):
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
        prior=jnp.where(commit, jnp.minimum(lane.prior, low), lane.prior),
    )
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
