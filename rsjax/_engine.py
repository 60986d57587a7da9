"""The batched layer: the one place where single-trajectory functions are vmapped, chunked,
early-exited and sharded over devices.

Every trajectory ("lane") has its own step h = T / n_p, where n_p, the number of steps per period,
is shared by the whole batch. The reference shape is then evaluated once per step for all lanes (as
one table per chunk of steps) and scaled per lane by M and T. Each device (shard_map) runs its own
loop over its lanes, kept sorted with the active ones first and stepped in blocks, so finished
trajectories cost nothing. Steps run in chunks. A chunk first runs the plain fixed step (the fast
path) while bounding every active lane's stiffness and how close |x^| can come to eps between grid
points; a lane whose bound times h passed the stability limit, or that came within WINDOW of eps,
has its chunk discarded and rerun (with the other such lanes of its block) on the careful path: each
step split into explicit substeps bounded by the local gain, or Rosenbrock-W steps where the gain is
large (rsjax._rosenbrock), with entries into the ball looked for inside every substep (the fast
path sees them at grid points only). Results are accumulated on the fly, so memory does not grow
with the number of steps. The program is compiled with XLA:CPU's multi-output fusion where rsjax._runtime
can ask for it, so each step's outputs are computed once; it therefore holds no scatter.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec as P

from ._events import cubic_min, slope2, slope2_uv
from ._laws import tracking_law
from ._model import State, lyapunov, norm2, stiffness, vector_field
from ._reference import Reference, scale
from ._rosenbrock import C_STAGE as W_STAGES, explicit_rate, w_step
from ._runtime import MOF_KEY, multi_output_fusion, prefer_vector_width
from ._steppers import TABLEAUX, effort_increment, hermite, rk_stages, rk_step

RUNNING, CONVERGED, FAILED, NOT_CONVERGED = 0, 1, 2, 3


@dataclasses.dataclass(frozen=True)
class EngineConfig:
    """Everything static about a run: changing any of these compiles anew; nothing else does."""

    method: str = "rk4"
    reference: Reference | None = None
    n_periods: int = 32          # |x^(kT)| recorded for k = 1..n_periods
    store_every: int = 0         # keep every m-th state for plots (0: none)
    n_store: int = 0
    chunk: int = 100             # steps between early-exit and stiffness checks (chunks also
                                 # end on period boundaries)
    block: int = 512             # lanes processed together; the unit of work skipped when inactive
    safe_block: int = 32         # stiff lanes rerun together with gain-bounded substeps
    dtype: str = "float64"
    stiff_limit: float = 1.0     # bound on (stiffness bound) x step; RK4 is stable to 2.78
    max_substeps: int = 200_000  # per step, before a lane is declared failed
    v_rtol: float = 1e-3         # V above V(0) (1 + v_rtol) flags a diverging lane (a blow-up
                                 # detector: truncation error alone stays far below this)
    records: bool = True         # track max |x^|, peak |u|, |v| and the effort (False: only what
                                 # the hitting times need; those come back NaN)
    shared: bool = True          # where every lane has the same k_u, k_v, M, T, eps, pass them as
                                 # scalars (prepare decides; False: always per-lane arrays)
    stiff_check: bool = True     # bound the stiffness on every step (False only to measure what
                                 # the check costs: rsjax bench)
    dip_check: bool = True       # look for entries between the grid points (False only to
                                 # measure what the check costs: rsjax bench)
    barriers: bool = True        # materialise stage values through conditionals (set by _compiled:
                                 # off where XLA's multi-output fusion does that job)


class Lane(NamedTuple):
    s: State
    status: object   # int8: RUNNING, CONVERGED, FAILED
    hit_k: object    # int32: the step in which |x^| fell below eps (or the lane failed), -1 if none
    n2max: object
    peak_u: object
    peak_v: object
    effort: object
    careful: object  # bool: this chunk saw a stiff step, or a step within reach of the ball
    hit_t0: object   # where in step hit_k the substep that entered the ball starts (0: the whole step)
    hit_h: object    # that substep's size (0: the whole step, h)
    hit_w: object    # bool: that substep was a W step (rsjax._rosenbrock)
    w_used: object   # bool: the lane took a W step somewhere (its error is then of order 3)
    prior: object    # the lowest earlier local minimum of |x^|^2 that stayed outside the ball
    g_prev: object   # |x^|^2 and its slope at the start of the step before (+inf, 0 when none)
    d_prev: object


# the Const fields that are scalars when every lane has the same parameters
SHARED = ("k_u", "k_v", "M", "T", "eps2", "h", "nsteps")


class Const(NamedTuple):
    k_u: object
    k_v: object
    M: object
    T: object
    eps2: object
    h: object
    nsteps: object   # int32: steps to the horizon for this lane
    vmax: object     # largest V accepted before the lane is declared diverging


def _active(lane: Lane, c: Const, k):
    """Lanes still running and short of their horizon at step k."""
    return (lane.status == RUNNING) & (k < c.nsteps)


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


# |x^| within this relative window of eps is watched closely: the careful path measures every
# approach that comes this close (Solution.prior_margin), and finds every dip into the ball
WINDOW = 0.025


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
    """Materialise ``tree`` once. Without XLA:CPU's multi-output fusion (see rsjax._runtime) every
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


# The W step takes over where explicit substeps would be many (the stiffness bound times the
# remaining step above W_FROM times the limit): below that, explicit substeps of the method's own
# order are cheap and more accurate than the W step's third order.
W_FROM = 16.0


def _careful_substep(tab, cfg, c: Const, s_: State, r0, rem, ref_frac, with_w=True):
    """One substep of the careful path from s_ (reference r0 there), at most ``rem`` long;
    ``ref_frac(dt)`` gives the reference dt into it.

    Where the lane is not stiff over the remainder (stiffness bound x rem <= stiff_limit): the
    method's explicit step over all of it. Where it is: a ROS34PW2 step (rsjax._rosenbrock), whose
    linearly implicit control channels take the gains' stiffness, so the substep is bounded only by
    the rest of the Jacobian it treats explicitly (a rate without the gains: one substep per step
    almost everywhere). Both are evaluated and one is kept per lane; ``with_w=False`` (a sub-block
    with no lane that stiff at the step's start, see _device_run) leaves the W step out, and a lane
    that turns that stiff within the step then takes explicit substeps. Returns (new state, exact
    slope at s_, substep size, effort increment, whether the W step was taken, controls at s_,
    reference at the substep's end)."""
    u0, v0 = tracking_law(s_, r0, c.k_u, c.k_v)
    lam = stiffness(s_, r0, c.k_u, c.k_v, v0)
    stiff = (lam * rem > W_FROM * cfg.stiff_limit) if with_w else jnp.zeros(jnp.shape(lam), bool)
    rate = jnp.where(stiff, explicit_rate(s_, v0), lam) if with_w else lam
    hs = jnp.minimum(rem, cfg.stiff_limit / jnp.maximum(rate, 1e-30))
    # the first stage's reference is r0 (XLA does not fold ph0 + 0 * x: it would evaluate the
    # reference, sines and all, once more)
    phases = set(tab.c) | {1.0} | (set(W_STAGES) if with_w else set())
    refs = {cq: r0 if cq == 0.0 else ref_frac(cq * hs) for cq in phases}
    new, ctrls, _ks = rk_stages(tab, s_, [refs[cq] for cq in tab.c], c.k_u, c.k_v, hs)
    d_effort = effort_increment(tab, ctrls, hs)
    if with_w:
        new_w, ctrls_w = w_step(s_, [refs[cq] for cq in W_STAGES], c.k_u, c.k_v, hs)
        new = State(*(jnp.where(stiff, a, b) for a, b in zip(new_w, new)))
        # the W step's effort by the trapezoid rule on its first and last stages (c = 0 and 1)
        (uw, vw) = ctrls_w[-1]
        d_effort = jnp.where(stiff, 0.5 * hs * (u0 * u0 + v0 * v0 + uw * uw + vw * vw), d_effort)
    return new, vector_field(s_, u0, v0), hs, d_effort, stiff, (u0, v0), refs[1.0]


def _substeps(tab, cfg, ref: Reference, s: State, c: Const, j, n_p, active, with_w=True):
    """Advance one step of size h in substeps (see _careful_substep), with the reference evaluated
    per lane at each substep's own phase. Stop after the first substep that enters the eps-ball,
    at its end or between its ends (the regulator switches off there), and return where it started,
    its size and which method took it; the substeps' interior minima that stayed outside are
    folded into ``low``."""

    def phase(rem):
        return (j + (c.h - rem) / c.h) / n_p

    def ref_at(ph):
        return _ref_at(ref, ph, c)

    def cond(st):
        s_, rem, *_rest, nsub, done = st
        return (rem > 0) & (nsub < cfg.max_substeps) & ~done

    def body(st):
        s_, rem, effort, pu, pv, sa, ha, tau_a, wa, wany, low, ent, nsub, done = st
        ph0 = phase(rem)

        def ref_frac(frac):   # the reference a fraction of the way into this substep
            return ref_at(ph0 + frac / (c.h * n_p))

        new, f0, hs, d_effort, used_w, (u0, v0), r_end = _careful_substep(
            tab, cfg, c, s_, ref_at(ph0), rem, ref_frac, with_w)
        rem_new = jnp.where(hs >= rem, jnp.zeros_like(rem), rem - hs)
        dip, _d1 = _dip(s_, f0, new, r_end, c, hs)
        inside = (norm2(new) < c.eps2) | (dip < c.eps2)
        now_done = inside | ~jnp.isfinite(norm2(new))
        keep_effort = ~inside
        return (new, rem_new, effort + jnp.where(keep_effort, d_effort, 0.0),
                jnp.maximum(pu, jnp.abs(u0)), jnp.maximum(pv, jnp.abs(v0)),
                s_, hs, c.h - rem, used_w, wany | used_w, jnp.where(inside, low, jnp.minimum(low, dip)),
                inside, nsub + 1, done | now_done)

    zero = jnp.zeros_like(c.h)
    init = (s, jnp.where(active, c.h, zero), zero, zero, zero, s, zero, zero, jnp.zeros_like(active),
            jnp.zeros_like(active), zero + jnp.inf, jnp.zeros_like(active), jnp.zeros((), jnp.int32), ~active)
    return jax.lax.while_loop(cond, body, init)


def _safe_lane(tab, cfg, ref, with_w, lane: Lane, c: Const, j, n_p, k):
    active = _active(lane, c, k)
    new, rem, d_effort, pu, pv, sa, ha, tau_a, wa, wany, low, ent, _n, _done = _substeps(
        tab, cfg, ref, lane.s, c, j, n_p, active, with_w)
    inside = active & ent
    exhausted = active & (rem > 0) & jnp.isfinite(norm2(new)) & ~inside
    # V is compared where the step stopped: its end, or the end of the substep that entered the ball
    ref_end = _ref_at(ref, (j + jnp.where(inside, tau_a + ha, c.h) / c.h) / n_p, c)
    # (pu, pv) are already the substeps' largest |u|, |v|: _bookkeep takes them as the step's peaks;
    # an entering substep is passed to it as a dip (-inf), the others' minima as approaches
    low = jnp.where(inside, -jnp.inf, low)
    out = _bookkeep(cfg, lane, c, active, new, [(pu, pv)], d_effort, ref_end, k, low, exhausted)
    out = out._replace(g_prev=jnp.full_like(lane.g_prev, jnp.inf), d_prev=jnp.zeros_like(lane.d_prev),
                       w_used=lane.w_used | (active & wany))
    # a lane that entered the ball in this step keeps the start of the substep that did it, for
    # _locate_lane to redo that one substep
    entered = (out.status == CONVERGED) & (lane.status == RUNNING)
    out = out._replace(s=State(*(jnp.where(entered, a, b) for a, b in zip(sa, out.s))),
                       hit_t0=jnp.where(entered, tau_a, lane.hit_t0),
                       hit_h=jnp.where(entered, ha, lane.hit_h),
                       hit_w=jnp.where(entered, wa, lane.hit_w))
    if cfg.records:   # the effort of the substeps before it
        out = out._replace(effort=jnp.where(entered, out.effort + d_effort, out.effort))
    return out


N_SAMPLES = 32   # points of the entering step's Hermite searched for the first entry


def _locate_lane(tab, cfg, ref, lane: Lane, c: Const, n_p):
    """For a lane that entered the ball in step hit_k: redo, from the kept state, the step (or, where
    the step was split, the substep) that entered, with the phases the engine used, and find the
    first root of |H(theta)|^2 = eps^2 on the cubic Hermite H through its end points and slopes.

    The entry may be a dip between the step's ends, so the bracket is the first of N_SAMPLES points
    inside the ball, or the Hermite's interior minimum where that comes first (a dip narrower than
    the samples); bisection then refines it. Where the Hermite has no point inside the ball at all
    (the step's test saw a dip at the rounding level), the hit is its closest approach.

    Then the lowest |x^|^2 of the entering dip: the tracking law (13)-(14) is continued past the
    entry (in substeps bounded by the stiffness, as on the substep path) until |x^| rises again.
    The regulator does not go there (it switches off at the entry); the depth says how far below
    eps the entry went, hence how fragile the hitting time is. Returns
    (state at the hit, time of the hit within step hit_k, effort up to it within the step, depth).
    """
    hit = (lane.status == CONVERGED) & (lane.hit_k >= 0)
    k = jnp.maximum(lane.hit_k, 0)
    j = jnp.mod(k, n_p)
    sa, tau_a = lane.s, lane.hit_t0
    hs = jnp.where(lane.hit_h > 0, lane.hit_h, c.h)
    ph0 = (j + tau_a / c.h) / n_p
    sb_e, _ = rk_step(tab, sa, [_ref_at(ref, ph0 + cq * hs / (c.h * n_p), c) for cq in tab.c],
                      c.k_u, c.k_v, hs)
    sb_w, _ = w_step(sa, [_ref_at(ref, ph0 + cq * hs / (c.h * n_p), c) for cq in W_STAGES],
                     c.k_u, c.k_v, hs)
    sb = State(*(jnp.where(lane.hit_w, a, b) for a, b in zip(sb_w, sb_e)))

    def f(s_, tau):
        r = _ref_at(ref, (j + tau / c.h) / n_p, c)
        return vector_field(s_, *tracking_law(s_, r, c.k_u, c.k_v))

    fa, fb = f(sa, tau_a), f(sb, tau_a + hs)

    def g(th):
        return norm2(hermite(sa, fa, sb, fb, hs, th)) - c.eps2

    zero = jnp.zeros_like(c.h)
    ths = (jnp.arange(1, N_SAMPLES + 1) / N_SAMPLES).astype(c.h.dtype)
    gs = jax.vmap(g)(ths)
    has_m, _, thm = cubic_min(norm2(sa), slope2(sa, fa), norm2(sb), slope2(sb, fb), hs)
    gm = g(thm)
    neg = gs < 0
    any_s = jnp.any(neg)
    th_s = ths[jnp.argmax(neg)]
    use_m = (gm < 0) & (~any_s | (thm < th_s))
    hi0 = jnp.where(use_m | ~any_s, thm, th_s)
    lo0 = jnp.floor(hi0 * N_SAMPLES - 1e-9) / N_SAMPLES   # a sample (or 0) still outside the ball
    found = any_s | (gm < 0)

    def bisect(_, lohi):
        lo, hi = lohi
        mid = 0.5 * (lo + hi)
        pos = g(mid) >= 0
        return jnp.where(pos, mid, lo), jnp.where(pos, hi, mid)

    lo, hi = jax.lax.fori_loop(0, 60, bisect, (zero + lo0, zero + hi0))
    # nothing inside the ball on the Hermite (the re-step differs from the engine's by rounding):
    # the closest approach if the step has one, else its end, where the engine saw the entry
    th = jnp.where(found, hi, jnp.where(has_m, thm, 1.0))
    s_hit = hermite(sa, fa, sb, fb, hs, th)

    def effort_rate(frac):
        s_ = hermite(sa, fa, sb, fb, hs, frac)
        u, v = tracking_law(s_, _ref_at(ref, (j + (tau_a + frac * hs) / c.h) / n_p, c), c.k_u, c.k_v)
        return u * u + v * v

    partial = th * hs / 6 * (effort_rate(zero) + 4 * effort_rate(0.5 * th) + effort_rate(th))

    # the depth of the entering dip: its lowest point on the rest of this step, then onwards
    low = jnp.minimum(jnp.min(jnp.where(ths >= th, gs, jnp.inf)), jnp.where(thm >= th, gm, jnp.inf))
    low = jnp.minimum(low, g(th)) + c.eps2

    def falling(cond):
        s_, t_, low, n, going = cond
        return going & (n < cfg.max_substeps) & (t_ < tau_a + hs + 0.5 * c.T + c.h)

    def onwards(st):
        s_, t_, low, n, going = st
        r0 = _ref_at(ref, (j + t_ / c.h) / n_p, c)
        _u0, v0 = tracking_law(s_, r0, c.k_u, c.k_v)
        lam = stiffness(s_, r0, c.k_u, c.k_v, v0)
        h2 = jnp.minimum(c.h, cfg.stiff_limit / jnp.maximum(lam, 1e-30))
        refs = [r0 if cq == 0.0 else _ref_at(ref, (j + (t_ + cq * h2) / c.h) / n_p, c) for cq in tab.c]
        new, _ctrls, ks = rk_stages(tab, s_, refs, c.k_u, c.k_v, h2)
        n2 = norm2(new)
        dip, d1 = _dip(s_, ks[0], new, _ref_at(ref, (j + (t_ + h2) / c.h) / n_p, c), c, h2)
        low = jnp.minimum(low, jnp.minimum(dip, n2))
        going = (d1 < 0) & jnp.isfinite(n2)
        return new, t_ + h2, low, n + 1, going

    init = (sb, tau_a + hs, low, jnp.zeros((), jnp.int32), hit & (slope2(sb, fb) < 0))
    _s, _t, low, _n, _g = jax.lax.while_loop(falling, onwards, init)
    started_inside = (lane.status == CONVERGED) & (lane.hit_k == -2)
    depth = jnp.where(hit, low, jnp.where(started_inside, norm2(lane.s), jnp.nan))
    s_out = State(*(jnp.where(hit, a, b) for a, b in zip(s_hit, lane.s)))
    return s_out, jnp.where(hit, tau_a + th * hs, zero), jnp.where(hit, partial, zero), depth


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
    periods = jnp.full((cfg.n_periods, n_loc), jnp.nan, dtype)
    store = jnp.full((cfg.n_store, 5, n_loc), jnp.nan, dtype)
    ids = jnp.arange(n_loc, dtype=jnp.int32)
    n_pf = n_p.astype(dtype)
    c_axes = _lane_axes(c)
    fast = jax.vmap(functools.partial(_fast_lane, tab, cfg), in_axes=(0, c_axes, None, None, None))
    safe_w, safe_e = (jax.vmap(functools.partial(_safe_lane, tab, cfg, ref, w), in_axes=(0, c_axes, None, None, None))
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
        if not cfg.n_periods:
            return periods
        return jax.lax.cond((jnp.mod(k_end, n_p) == 0) & (i >= 0) & (i < cfg.n_periods),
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

        def safe_steps(lane, c_sub, store):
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

                lane = merge(merge(out, need_sub, safe_e), need_w, safe_w)
                return lane, store_state(k, lane, store)
            return jax.lax.fori_loop(0, length, body, (lane, store))

        # the previous chunk tested its own last step: this one starts with no step before it
        lane = lane._replace(careful=jnp.zeros_like(lane.careful), g_prev=jnp.full_like(lane.g_prev, jnp.inf),
                             d_prev=jnp.zeros_like(lane.d_prev))
        if cfg.dtype == "float32" and cfg.chunk % 2 == 0:
            # Two steps per loop iteration where a step is cheap enough for the loop's own cost to
            # show (float32: about 8% faster; float64 gains nothing and would only compile longer).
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
        stiff = fast_lane.careful
        S = min(cfg.safe_block, B)

        def redo_stiff(carry):
            order = jnp.argsort(~stiff, stable=True)
            # where each lane sits in ``order``: merging back is then a gather, not a scatter
            # (XLA:CPU's multi-output fusion cannot emit sibling scatters)
            pos = jnp.argsort(order)
            back = jnp.mod(pos, S)      # and where in its sub-block

            def redo(i, carry):
                acc_lane, acc_store = carry
                idx = jax.lax.dynamic_slice_in_dim(order, i * S, S)
                sub_lane, sub_c, sub_store = _take((lane, cb, store), idx)
                sub_lane, sub_store = safe_steps(sub_lane, sub_c, sub_store)
                mine = stiff & (pos // S == i)
                return jax.tree_util.tree_map(lambda a, v: jnp.where(mine, jnp.take(v, back, axis=-1), a),
                                              (acc_lane, acc_store), (sub_lane, sub_store))

            n_sub = (jnp.sum(stiff.astype(jnp.int32)) + S - 1) // S
            return jax.lax.fori_loop(0, n_sub, redo, carry)

        # most chunks have no stiff lane: they skip the sorting too
        lane, store = jax.lax.cond(jnp.any(stiff), redo_stiff, lambda carry: carry, (fast_lane, fast_store))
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


@functools.lru_cache(maxsize=64)
def _compiled(cfg: EngineConfig, n_dev: int):
    mof = multi_output_fusion()
    cfg = dataclasses.replace(cfg, barriers=not mof)
    devices = np.array(jax.devices()[:n_dev])
    mesh = Mesh(devices, ("lanes",))
    lanes = P("lanes")
    out_specs = dict(state=P(None, "lanes"), status=lanes, hit_k=lanes, tau_hit=lanes, effort=lanes,
                     entry_n2=lanes, prior_n2=lanes, w_used=lanes,
                     n2max=lanes, peak_u=lanes, peak_v=lanes, periods=P(None, "lanes"),
                     store=P(None, None, "lanes"), ids=lanes)
    one = P()
    c_specs = Const(*(one if cfg.shared and f in SHARED else lanes for f in Const._fields))
    fn = jax.shard_map(functools.partial(_device_run, cfg), mesh=mesh,
                       in_specs=(lanes, c_specs, one, one, one), out_specs=out_specs, check_vma=False)
    options = {MOF_KEY: True} if mof else {}
    if prefer_vector_width():
        options["xla_cpu_prefer_vector_width"] = prefer_vector_width()
    return jax.jit(fn, compiler_options=options or None)


def fusion_mode() -> str:
    """How the engine is compiled here: "multi-output" (XLA's multi-output fusion) or "barriers"."""
    return "multi-output" if multi_output_fusion() else "barriers"


def block_size(n: int, n_dev: int, block: int) -> int:
    """The block: the configured size, or the next power of two above the lanes per device."""
    per_dev = -(-n // n_dev)
    return min(block, 1 << max(3, (per_dev - 1).bit_length()))


class Prepared(NamedTuple):
    fn: object       # the jitted, sharded engine for this configuration
    args: tuple      # its device arguments
    finish: object   # device output -> dict of host arrays in input order


def prepare(cfg: EngineConfig, x0: np.ndarray, prm: dict, n_p: int, tf: float,
            n_dev: int | None = None) -> Prepared:
    """Lay out flat lanes for the engine. x0: (N, 5); prm: dict of (N,) float64 arrays k_u, k_v,
    M, T, eps. Lanes are padded per device to whole blocks; padding lanes are never active.
    Where every lane has the same parameters they are passed as scalars (EngineConfig.shared)."""
    dtype = jnp.dtype(cfg.dtype)
    n = x0.shape[0]
    shared = cfg.shared and all(np.all(prm[k] == prm[k][0]) for k in ("k_u", "k_v", "M", "T", "eps"))
    n_dev = max(1, min(n_dev or len(jax.devices()), n))
    B = block_size(n, n_dev, cfg.block)
    cfg = dataclasses.replace(cfg, block=B, shared=bool(shared))
    per_dev = -(-(-(-n // n_dev)) // B) * B
    pad = per_dev * n_dev - n
    x0p = np.concatenate([x0, np.repeat(x0[:1], pad, axis=0)]) if pad else x0
    prm = {k: np.concatenate([v, np.repeat(v[:1], pad)]) if pad else v for k, v in prm.items()}
    h = prm["T"] / n_p
    nsteps = np.ceil(tf / h - 1e-9).astype(np.int64)
    if pad:
        nsteps[n:] = 0
    n2_0 = (x0p ** 2).sum(axis=1)
    rtol = cfg.v_rtol
    inside0 = n2_0 < prm["eps"] ** 2
    # padding lanes start "converged" (with no step to locate), so they are never active
    status0 = np.where(inside0 | (np.arange(len(h)) >= n), CONVERGED, RUNNING).astype(np.int8)
    as_ = functools.partial(jnp.asarray, dtype=dtype)
    zeros = np.zeros(len(h))
    lane = Lane(
        s=State(*(as_(x0p[:, i]) for i in range(5))),
        status=jnp.asarray(status0), hit_k=jnp.asarray(np.where(status0 == CONVERGED, -2, -1).astype(np.int32)),
        n2max=as_(n2_0), peak_u=as_(zeros), peak_v=as_(zeros), effort=as_(zeros),
        careful=jnp.zeros(len(h), bool), hit_t0=as_(zeros), hit_h=as_(zeros), hit_w=jnp.zeros(len(h), bool),
        w_used=jnp.zeros(len(h), bool),
        prior=as_(np.full(len(h), np.inf)), g_prev=as_(np.full(len(h), np.inf)), d_prev=as_(zeros),
    )
    const = Const(k_u=as_(prm["k_u"]), k_v=as_(prm["k_v"]), M=as_(prm["M"]), T=as_(prm["T"]),
                  eps2=as_(prm["eps"] ** 2), h=as_(h), nsteps=jnp.asarray(nsteps.astype(np.int32)),
                  vmax=as_(0.5 * n2_0 * (1 + rtol) + 1e-300))
    if shared:
        const = const._replace(**{f: getattr(const, f)[0] for f in SHARED})
    args = (lane, const, jnp.asarray(n_p, jnp.int32), jnp.asarray(int(nsteps.max()), jnp.int32),
            as_(1.0))

    def finish(out):
        out = {k: np.asarray(v) for k, v in out.items()}
        # lanes were permuted on the device; ids are positions within each device's shard
        ids = out.pop("ids").astype(np.int64) + np.repeat(np.arange(n_dev) * per_dev, per_dev)
        res = {}
        for k, v in out.items():
            back = np.empty_like(v)
            back[..., ids] = v
            res[k] = back[..., :n]
        if not cfg.records:
            for k in ("n2max", "peak_u", "peak_v", "effort"):
                res[k] = np.full(n, np.nan)
        res["h"] = h[:n]
        res["nsteps"] = nsteps[:n]
        return res

    return Prepared(_compiled(cfg, n_dev), args, finish)


def run(cfg: EngineConfig, x0: np.ndarray, prm: dict, n_p: int, tf: float, n_dev: int | None = None):
    """Run the engine on flat lanes (see prepare); returns a dict of host arrays in input order."""
    p = prepare(cfg, x0, prm, n_p, tf, n_dev)
    return p.finish(p.fn(*p.args))
