"""The tracking law (13)-(14) and the regulator (16)-(17), for ONE trajectory."""

from __future__ import annotations

import jax.numpy as jnp

from ._model import State, bracket, norm2, vector_field
from ._reference import PAPER, Reference, reference_values


def tracking_law(s: State, ref, k_u, k_v):
    """(u, v) = (u_r + u~, v_r + v~) with u~, v~ from (13)-(14)."""
    P = bracket(s)
    u = ref.u_r - ref.v_r * P - k_u * (s.x - ref.x_r)
    v = ref.v_r - k_v * (s.y - ref.y_r + s.x * P)
    return u, v


def regulator(s: State, ref, k_u, k_v, eps):
    """(16)-(17): the tracking law while |x^| >= eps, zero once |x^| < eps.

    Both controls switch on the norm of the whole state |x^|; the paper's (16) prints |x|, but (17),
    the text before Theorem 2 ("the controllers will be set as the zero value") and Theorem 2's claim
    |x^(t)| < eps for all t >= T all need the same switch on |x^|.
    """
    u, v = tracking_law(s, ref, k_u, k_v)
    on = norm2(s) >= eps * eps
    zero = jnp.zeros_like(u)
    return jnp.where(on, u, zero), jnp.where(on, v, zero)


def closed_loop(t, s: State, params, reference: Reference = PAPER, *, switch: bool = True) -> State:
    """The right-hand side of the closed loop (1) + (16)-(17) (or (13)-(14) if ``switch=False``)
    at time t, for one trajectory. ``params`` is an rsjax.Params."""
    ref = reference_values(reference, t, params.M, params.T)
    if switch:
        u, v = regulator(s, ref, params.k_u, params.k_v, params.eps)
    else:
        u, v = tracking_law(s, ref, params.k_u, params.k_v)
    return vector_field(s, u, v)
