"""Entries into the eps-ball inside a step, for ONE trajectory (vmapped in rsjax._engine).

|x^| oscillates with period T/2 and its minima shrink slowly, so the first entry into the ball is
often a brief dip just below eps that falls between two grid points: both ends of the step are
outside. Each step therefore fits the cubic Hermite of g = |x^|^2 through its end values and
slopes (g' = 2 x^ . f, with f the step's own first and last stage slopes, so the test costs no
extra evaluation of the vector field) and asks whether its interior minimum goes below eps^2. The
same minimum, where it stays above eps^2, is an earlier approach: the closest one is kept, because
an approach that comes within a hair of eps is where a tiny change of eps, of the state or of the
step moves the hitting time by about T/2 (a near miss).
"""

from __future__ import annotations

import jax.numpy as jnp

from ._model import State, bracket


def slope2(s: State, f: State):
    """d|x^|^2/dt = 2 x^ . f at the state s with slope f."""
    return 2.0 * (s.x * f.x + s.y * f.y + s.z1 * f.z1 + s.z2 * f.z2 + s.z3 * f.z3)


def slope2_uv(s: State, u, v):
    """d|x^|^2/dt under controls (u, v), with f of system (1): 2 (x u + v (y + x (z1 + x z2 + y z3)))."""
    return 2.0 * (s.x * u + v * (s.y + s.x * bracket(s)))


def cubic_min(g0, d0, g1, d1, h):
    """The minimum inside a step where |x^|^2 falls at its start and rises at its end (d0 < 0 < d1),
    on the cubic Hermite through (g0, d0) and (g1, d1) on a step of size h:
    ``(exists, value, theta)``, theta the fraction of the step; value is +inf where the step has
    no such minimum.

    Only such a step holds a minimum of the function itself: a cubic that still falls (or already
    rises) at both ends can wiggle where the data jump in curvature (the reference's kinks at
    multiples of T/2), an artefact of the interpolant, not an approach. With
    H(theta) = g0 + a1 theta + a2 theta^2 + a3 theta^3 and H'(0) < 0 < H'(1), H' has exactly one
    root in (0, 1), where H'' = 2 sqrt(D) > 0 (D = a2^2 - 3 a1 a3): -a1 / (a2 + sqrt(D)), a form
    that also holds when the cubic degenerates to a parabola (a3 = 0) and does not cancel.
    """
    a1 = h * d0
    b1 = h * d1
    dg = g1 - g0
    a2 = 3.0 * dg - 2.0 * a1 - b1
    a3 = a1 + b1 - 2.0 * dg
    disc = a2 * a2 - 3.0 * a1 * a3
    den = a2 + jnp.sqrt(jnp.maximum(disc, 0.0))
    nz = den != 0.0
    th = -a1 / jnp.where(nz, den, 1.0)
    exists = (d0 < 0.0) & (d1 > 0.0) & nz & (th > 0.0) & (th < 1.0)
    th = jnp.clip(th, 0.0, 1.0)
    val = g0 + th * (a1 + th * (a2 + th * a3))
    return exists, jnp.where(exists, val, jnp.inf), th
