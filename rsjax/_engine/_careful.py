"""The careful path's lane kernels: a step split into explicit substeps bounded by the local gain, or
Rosenbrock-W steps where the gain is large, with entries into the ball looked for inside every
substep."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .._laws import tracking_law
from .._model import State, norm2, stiffness, vector_field
from .._reference import Reference
from .._rosenbrock import C_STAGE as W_STAGES
from .._rosenbrock import explicit_rate, w_step
from .._steppers import effort_increment, rk_stages
from ._config import CONVERGED, RUNNING, Const, Lane
from ._config import active as _active
from ._fast import _bookkeep, _dip, _ref_at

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
    use_w = (lam * rem > W_FROM * cfg.stiff_limit) if with_w else jnp.zeros(jnp.shape(lam), bool)
    rate = jnp.where(use_w, explicit_rate(s_, v0), lam) if with_w else lam
    hs = jnp.minimum(rem, cfg.stiff_limit / jnp.maximum(rate, 1e-30))
    # the first stage's reference is r0 (XLA does not fold ph0 + 0 * x: it would evaluate the
    # reference, sines and all, once more)
    phases = set(tab.c) | {1.0} | (set(W_STAGES) if with_w else set())
    refs = {cq: r0 if cq == 0.0 else ref_frac(cq * hs) for cq in phases}
    new, ctrls, _ks = rk_stages(tab, s_, [refs[cq] for cq in tab.c], c.k_u, c.k_v, hs)
    d_effort = effort_increment(tab, ctrls, hs)
    if with_w:
        new_w, ctrls_w = w_step(s_, [refs[cq] for cq in W_STAGES], c.k_u, c.k_v, hs)
        new = State(*(jnp.where(use_w, a, b) for a, b in zip(new_w, new)))
        # the W step's effort by the trapezoid rule on its first and last stages (c = 0 and 1)
        (uw, vw) = ctrls_w[-1]
        d_effort = jnp.where(use_w, 0.5 * hs * (u0 * u0 + v0 * v0 + uw * uw + vw * vw), d_effort)
    return new, vector_field(s_, u0, v0), hs, d_effort, use_w, (u0, v0), refs[1.0]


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

        def ref_frac(frac):  # the reference a fraction of the way into this substep
            return ref_at(ph0 + frac / (c.h * n_p))

        new, f0, hs, d_effort, used_w, (u0, v0), r_end = _careful_substep(
            tab, cfg, c, s_, ref_at(ph0), rem, ref_frac, with_w
        )
        rem_new = jnp.where(hs >= rem, jnp.zeros_like(rem), rem - hs)
        dip, _d1 = _dip(s_, f0, new, r_end, c, hs)
        inside = (norm2(new) < c.eps2) | (dip < c.eps2)
        now_done = inside | ~jnp.isfinite(norm2(new))
        keep_effort = ~inside
        return (
            new,
            rem_new,
            effort + jnp.where(keep_effort, d_effort, 0.0),
            jnp.maximum(pu, jnp.abs(u0)),
            jnp.maximum(pv, jnp.abs(v0)),
            s_,
            hs,
            c.h - rem,
            used_w,
            wany | used_w,
            jnp.where(inside, low, jnp.minimum(low, dip)),
            inside,
            nsub + 1,
            done | now_done,
        )

    zero = jnp.zeros_like(c.h)
    init = (
        s,
        jnp.where(active, c.h, zero),
        zero,
        zero,
        zero,
        s,
        zero,
        zero,
        jnp.zeros_like(active),
        jnp.zeros_like(active),
        zero + jnp.inf,
        jnp.zeros_like(active),
        jnp.zeros((), jnp.int32),
        ~active,
    )
    return jax.lax.while_loop(cond, body, init)


def _careful_lane(tab, cfg, ref, with_w, lane: Lane, c: Const, j, n_p, k):
    active = _active(lane, c, k)
    new, rem, d_effort, pu, pv, sa, ha, tau_a, wa, wany, low, ent, _n, _done = _substeps(
        tab, cfg, ref, lane.s, c, j, n_p, active, with_w
    )
    inside = active & ent
    exhausted = active & (rem > 0) & jnp.isfinite(norm2(new)) & ~inside
    # V is compared where the step stopped: its end, or the end of the substep that entered the ball
    ref_end = _ref_at(ref, (j + jnp.where(inside, tau_a + ha, c.h) / c.h) / n_p, c)
    # (pu, pv) are already the substeps' largest |u|, |v|: _bookkeep takes them as the step's peaks;
    # an entering substep is passed to it as a dip (-inf), the others' minima as approaches
    low = jnp.where(inside, -jnp.inf, low)
    out = _bookkeep(cfg, lane, c, active, new, [(pu, pv)], d_effort, ref_end, k, low, exhausted)
    out = out._replace(
        g_prev=jnp.full_like(lane.g_prev, jnp.inf),
        d_prev=jnp.zeros_like(lane.d_prev),
        w_used=lane.w_used | (active & wany),
    )
    # a lane that entered the ball in this step keeps the start of the substep that did it, for
    # _locate_lane to redo that one substep
    entered = (out.status == CONVERGED) & (lane.status == RUNNING)
    out = out._replace(
        s=State(*(jnp.where(entered, a, b) for a, b in zip(sa, out.s))),
        hit_t0=jnp.where(entered, tau_a, lane.hit_t0),
        hit_h=jnp.where(entered, ha, lane.hit_h),
        hit_w=jnp.where(entered, wa, lane.hit_w),
    )
    if cfg.records:  # the effort of the substeps before it
        out = out._replace(effort=jnp.where(entered, out.effort + d_effort, out.effort))
    return out
