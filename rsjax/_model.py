"""System (1), the tracking error (9), the Lyapunov function V, and a stiffness bound; all for ONE
trajectory (scalars in, scalars out), to be vmapped in one place (rsjax._engine)."""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from ._types import Real


class State(NamedTuple):
    """(x, y, z1, z2, z3) of system (1). Fields are scalars for one trajectory; vmapping over a State
    of arrays gives the structure-of-arrays layout the engine runs on."""

    x: Real
    y: Real
    z1: Real
    z2: Real
    z3: Real


def as_state(v) -> State:
    """A State from anything indexable with 5 entries along its last axis."""
    return State(*(v[..., i] for i in range(5)))


def vector_field(s: State, u, v) -> State:
    """System (1): x' = u, y' = v, z1' = x v, z2' = x^2 v, z3' = x y v."""
    xv = s.x * v
    return State(u, v, xv, s.x * xv, s.y * xv)


def norm2(s: State):
    """|x^|^2, the squared norm of the state of (1)."""
    return s.x * s.x + s.y * s.y + s.z1 * s.z1 + s.z2 * s.z2 + s.z3 * s.z3


def tracking_error(s: State, ref) -> State:
    """x~ of (9), corrected: x_e = x - x_r and y_e = y - y_r (the paper prints x - x_e)."""
    return State(s.x - ref.x_r, s.y - ref.y_r, s.z1, s.z2, s.z3)


def lyapunov(s: State, ref):
    """V = |x~|^2 / 2 of Section II."""
    return 0.5 * norm2(tracking_error(s, ref))


def bracket(s: State):
    """z1 + x z2 + y z3, the bracket of (12)-(14) (the paper's (12) prints z1 + x_2 + y_3)."""
    return s.z1 + s.x * s.z2 + s.y * s.z3


def stiffness(s: State, ref, k_u, k_v, v):
    """An upper bound on the spectral radius of the closed-loop Jacobian of (1) with (13)-(14).

    The Jacobian factors as J = A B^T with A = [e1, b, c_x, c_y], B = [grad u, grad v, v e1, v e2],
    b = (0, 1, x, x^2, xy) the v-channel direction, c_x = (0, 0, 1, 2x, y), c_y = (0, 0, 0, 0, x).
    The non-zero eigenvalues of J are those of the 4x4 matrix B^T A, whose spectral radius is
    bounded by its infinity norm, computed here row by row. The v-row, k_v (1 + x z3 + x^2 + x^4 +
    x^2 y^2 + ...), is the stiff channel that grows like x^4 away from the origin.
    """
    x, y, z1, z2, z3 = s
    vr = ref.v_r
    x2 = x * x
    q = 1.0 + x2 + y * y
    r = q + x2
    ax, ay = jnp.abs(x), jnp.abs(y)
    # z1 + 2 x z2 + y z3 written as the bracket plus x z2: the step has the bracket already
    row_u = jnp.abs(k_u + vr * z2) + jnp.abs(vr) * (jnp.abs(z3 + x * q) + r + ax * ay)
    row_v = k_v * (jnp.abs(bracket(s) + x * z2) + jnp.abs(1.0 + x * (z3 + x * q)) + ax * (r + ax * ay))
    return jnp.maximum(jnp.maximum(row_u, row_v), jnp.abs(v))
