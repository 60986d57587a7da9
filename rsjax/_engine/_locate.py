"""Event location: where inside its step (or substep) a lane entered the eps-ball, and how deep the
entering dip went."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .._events import cubic_min, slope2
from .._laws import tracking_law
from .._model import State, norm2, stiffness, vector_field
from .._rosenbrock import C_STAGE as W_STAGES
from .._rosenbrock import w_step
from .._steppers import hermite, rk_stages, rk_step
from ._config import CONVERGED, Const, Lane
from ._fast import _dip, _ref_at

N_SAMPLES = 32  # points of the entering step's Hermite searched for the first entry


def _locate_lane(tab, cfg, ref, with_w: bool, lane: Lane, c: Const, n_p):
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
    sb, _ = rk_step(tab, sa, [_ref_at(ref, ph0 + cq * hs / (c.h * n_p), c) for cq in tab.c], c.k_u, c.k_v, hs)
    if with_w:  # (the scheduler sends the lanes that entered in a W step here, and only those)
        sb_w, _ = w_step(
            sa, [_ref_at(ref, ph0 + cq * hs / (c.h * n_p), c) for cq in W_STAGES], c.k_u, c.k_v, hs
        )
        sb = State(*(jnp.where(lane.hit_w, a, b) for a, b in zip(sb_w, sb)))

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
    th = _first_entry(g, ths, gs, has_m, thm, gm, zero)
    s_hit = hermite(sa, fa, sb, fb, hs, th)

    def effort_rate(frac):
        s_ = hermite(sa, fa, sb, fb, hs, frac)
        u, v = tracking_law(s_, _ref_at(ref, (j + (tau_a + frac * hs) / c.h) / n_p, c), c.k_u, c.k_v)
        return u * u + v * v

    partial = th * hs / 6 * (effort_rate(zero) + 4 * effort_rate(0.5 * th) + effort_rate(th))

    # the depth of the entering dip: its lowest point on the rest of this step, then onwards
    low = jnp.minimum(jnp.min(jnp.where(ths >= th, gs, jnp.inf)), jnp.where(thm >= th, gm, jnp.inf))
    low = jnp.minimum(low, g(th)) + c.eps2

    init = (sb, tau_a + hs, low, jnp.zeros((), jnp.int32), hit & (slope2(sb, fb) < 0))
    low = _dip_bottom(tab, cfg, ref, c, j, n_p, tau_a + hs, init)
    started_inside = (lane.status == CONVERGED) & (lane.hit_k == -2)
    depth = jnp.where(hit, low, jnp.where(started_inside, norm2(lane.s), jnp.nan))
    s_out = State(*(jnp.where(hit, a, b) for a, b in zip(s_hit, lane.s)))
    return s_out, jnp.where(hit, tau_a + th * hs, zero), jnp.where(hit, partial, zero), depth


def _dip_bottom(tab, cfg, ref, c: Const, j, n_p, t_end, init):
    """The lowest |x^|^2 of the dip onwards from the entering step's end (the tracking law, in
    substeps bounded by the stiffness, until |x^| rises again, or T/2 and a step later)."""

    def falling(cond):
        s_, t_, low, n, going = cond
        return going & (n < cfg.max_substeps) & (t_ < t_end + 0.5 * c.T + c.h)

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

    return jax.lax.while_loop(falling, onwards, init)[2]


def _first_entry(g, ths, gs, has_m, thm, gm, zero):
    """The first root of g (|H|^2 - eps^2 on the step's Hermite) from the samples gs at ths and the
    Hermite's interior minimum gm at thm: bracketed by the first sample inside the ball (or that
    minimum, where it comes first), then bisected."""
    neg = gs < 0
    any_s = jnp.any(neg)
    th_s = ths[jnp.argmax(neg)]
    use_m = (gm < 0) & (~any_s | (thm < th_s))
    hi0 = jnp.where(use_m | ~any_s, thm, th_s)
    lo0 = jnp.floor(hi0 * N_SAMPLES - 1e-9) / N_SAMPLES  # a sample (or 0) still outside the ball
    found = any_s | (gm < 0)

    def bisect(_, lohi):
        lo, hi = lohi
        mid = 0.5 * (lo + hi)
        pos = g(mid) >= 0
        return jnp.where(pos, mid, lo), jnp.where(pos, hi, mid)

    _lo, hi = jax.lax.fori_loop(0, 60, bisect, (zero + lo0, zero + hi0))
    # nothing inside the ball on the Hermite (the re-step differs from the engine's by rounding):
    # the closest approach if the step has one, else its end, where the engine saw the entry
    return jnp.where(found, hi, jnp.where(has_m, thm, 1.0))
