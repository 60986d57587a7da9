"""The adaptive path's events, for ONE lane: where a step's cubic Hermite of |x^|^2 enters the ball
or has a minimum near it (rsjax._engine._adaptive_lane aims its next attempt there), the first root
of an entry, and the state, oscillator and controls at the entry."""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp

from .._events import cubic_min, slope2
from .._laws import tracking_law
from .._margins import WINDOW
from .._model import norm2
from .._reference import Reference, scale
from .._steppers import hermite
from .._types import Real

# a lane, its constants and a step's stages (rsjax._engine._adaptive_lane's Lane, Const, Stages,
# which import this module)
Lane = Const = Stages = Any

# an event closer than this fraction of the step to one of its ends is taken on the step's Hermite
# (no aiming)
AIM_FLOOR = 1e-3
# the first root of g = eps^2 on a step's Hermite: bisections to a bracket, then Newton steps
BISECT, NEWTON = 8, 3


def ref_at(ref: Reference, t, c: Const):
    return scale(ref.shape(jnp.mod(t / c.T, 1.0)), c.M, c.T)


def first_root(g0, d0h, g1, d1h, hi, eps2):
    """The first root of the cubic Hermite H(theta) = eps^2 (H(0) = g0 > eps^2, slopes d0h, d1h
    per unit theta) on (0, hi], where H(hi) <= eps^2: BISECT bisections, then NEWTON Newton steps
    kept inside the bracket (H is monotone there: see the bracket's choice in attempt)."""
    dg = g1 - g0
    a2 = 3.0 * dg - 2.0 * d0h - d1h
    a3 = d0h + d1h - 2.0 * dg

    def H(th):
        return g0 + th * (d0h + th * (a2 + th * a3))

    lo = jnp.zeros_like(hi)
    for _ in range(BISECT):
        mid = 0.5 * (lo + hi)
        out = H(mid) > eps2
        lo, hi = jnp.where(out, mid, lo), jnp.where(out, hi, mid)
    th = hi
    for _ in range(NEWTON):
        dH = d0h + th * (2.0 * a2 + 3.0 * a3 * th)
        step = (H(th) - eps2) / jnp.where(dH != 0.0, dH, 1.0)
        th = jnp.clip(th - step, lo, hi)
    return th


def _hermite1(a, da, b, db, h, th):
    return (
        (1 + 2 * th) * (1 - th) ** 2 * a
        + th * (1 - th) ** 2 * h * da
        + th * th * (3 - 2 * th) * b
        + (th * th * (th - 1) * h * db)
    )


class Events(NamedTuple):
    """What a step within tolerance holds: its Hermite's interior minimum (exists_m, pm at thm),
    the first root th_r of an entry, and what the lane does about them."""

    exists_m: Real
    pm: Real
    thm: Real
    th_r: Real
    d1: Real
    near_m: Real
    take_hit: Real
    aim_hit: Real
    aim: Real
    accept: Real


def _events(lane: Lane, c: Const, st: Stages, h, cap, good, depth_mode) -> Events:
    g0, g1 = norm2(lane.s), norm2(st.s1)
    d0, d1 = slope2(lane.s, st.ks[0]), slope2(st.s1, st.ks[-1])
    exists_m, pm, thm = cubic_min(g0, d0, g1, d1, h)
    dip_in = exists_m & (pm < c.eps2)
    entry = (g1 < c.eps2) | dip_in
    th_r = first_root(g0, h * d0, g1, h * d1, jnp.where(dip_in, thm, 1.0), c.eps2)
    near_m = exists_m & (pm < c.eps2 * (1.0 + WINDOW) ** 2) & ~dip_in
    # an event within AIM_FLOOR of the step's start or AIM_FLOOR of its end is taken on the step's
    # Hermite (exact at the ends, so close there); one in between is aimed at: the next attempt ends
    # on it, and the aim is repeated on that shorter step until the event is at its end
    at_end_r = (th_r < AIM_FLOOR) | (th_r > 1.0 - AIM_FLOOR) | (h < AIM_FLOOR * cap)
    at_end_m = (thm <= AIM_FLOOR) | (thm >= 1.0 - AIM_FLOOR) | (h < AIM_FLOOR * cap)
    take_hit = ~depth_mode & entry & at_end_r
    aim_hit = ~depth_mode & entry & ~at_end_r
    aim_min = ~depth_mode & near_m & ~at_end_m
    # DEPTH mode: the entering dip's lowest point, aimed at in the same way
    aim_dmin = depth_mode & exists_m & ~at_end_m
    aim = good & (aim_hit | aim_min | aim_dmin)
    return Events(exists_m, pm, thm, th_r, d1, near_m, take_hit, aim_hit, aim, good & ~aim)


def _entry(ref: Reference, lane: Lane, c: Const, st: Stages, h, th_r):
    """The state, oscillator and controls at the entry: the Hermite root of the entering step
    (short, so its Hermite is close); the oscillator too is taken on its own Hermite."""
    s_at = hermite(lane.s, st.ks[0], st.s1, st.ks[-1], h, th_r)
    sn_at = _hermite1(lane.sn, st.ko[0][0], st.sn1, st.ko[-1][0], h, th_r)
    cs_at = _hermite1(lane.cs, st.ko[0][1], st.cs1, st.ko[-1][1], h, th_r)
    if ref.harmonic is not None:
        r_at = scale(ref.harmonic(sn_at, cs_at, lane.first != 0), c.M, c.T)
    else:
        r_at = ref_at(ref, lane.t + th_r * h, c)
    return s_at, sn_at, cs_at, tracking_law(s_at, r_at, c.k_u, c.k_v)
