"""A linearly implicit step for stiff trajectories: the Rosenbrock-W method ROS34PW2 of Rang and
Angermann (2005; 4 stages, order 3, L-stable, stiffly accurate), for ONE trajectory.

The closed loop is stiff through its two control channels: J = e1 grad(u)^T + b grad(v)^T + R, where
b = (0, 1, x, x^2, xy) is the v-direction of (1), and grad(v) = -k_v (...) grows like k_v x^4 away
from the origin. R = v ((0, 0, 1, 2x, y) e1^T + (0, 0, 0, 0, x) e2^T), the z-rows' dependence on x
and y at fixed v, is nilpotent and carries no gain. A W-method keeps its order with any matrix in
place of J, so the step uses the rank-2 part T = U V^T (U = [e1, b], V = [grad u, grad v]), taken at
the step's start, and each stage's solve with I - h gamma T is a 2x2 one by Sherman-Morrison-Woodbury:
    (I - h gamma U V^T)^{-1} r = r + h gamma U (I - h gamma V^T U)^{-1} V^T r.
The time derivative of the right-hand side is left out, as a W-method allows (the reference is
smooth inside every step: its kinks at multiples of T/2 are on the grid).

Stages in the transformed variables (Hairer and Wanner, IV.7), no product with J needed:
    (I - h gamma T) u_i = h gamma f(t + c_i h, y + sum_j A_ij u_j) + gamma sum_j C_ij u_j,
    y_new = y + sum_i m_i u_i.
"""

from __future__ import annotations

from ._laws import tracking_law
from ._model import State, bracket, vector_field

GAMMA = 0.435866521508459
# ROS34PW2 in the standard form: alpha (stage arguments), Gamma (lower triangular, diagonal GAMMA)
# and b; the transformed A = alpha Gamma^-1, C = diag(1/gamma) - Gamma^-1, m = b Gamma^-1 below are
# computed from them once, at import (tests/test_rosenbrock.py checks the order conditions).
_ALPHA = ((), (0.87173304301691801,), (0.84457060015369423, -0.11299064236484185), (0.0, 0.0, 1.0))
_GAMMA = (
    (),
    (-0.87173304301691801,),
    (-0.90338057013044082, 0.054180672388095326),
    (0.24212380706095346, -1.2232505839045147, 0.54526025533510214),
)
_B = (0.24212380706095346, -1.2232505839045147, 1.5452602553351020, GAMMA)
ORDER = 3


def _transformed():
    import numpy as np

    s = len(_B)
    al = np.zeros((s, s))
    G = np.diag(np.full(s, GAMMA))
    for i in range(s):
        al[i, :i] = _ALPHA[i]
        G[i, :i] = _GAMMA[i]
    Gi = np.linalg.inv(G)
    A = al @ Gi
    C = np.diag(np.diag(Gi)) - Gi
    m = np.asarray(_B) @ Gi
    c = al.sum(axis=1)
    tidy = lambda v: 0.0 if abs(v) < 1e-14 else float(v)  # noqa: E731 (exact zeros stay zeros)
    return (
        tuple(tuple(tidy(A[i, j]) for j in range(i)) for i in range(s)),
        tuple(tuple(tidy(C[i, j]) for j in range(i)) for i in range(s)),
        tuple(tidy(v) for v in m),
        tuple(tidy(v) for v in c),
    )


A_T, C_T, M_T, C_STAGE = _transformed()


def _channels(s: State, ref, k_u, k_v):
    """grad u and grad v of the tracking law (13)-(14) at s, and b."""
    x, y, z1, z2, z3 = s
    P = bracket(s)
    vr = ref.v_r
    gu = (-vr * z2 - k_u, -vr * z3, -vr, -vr * x, -vr * y)
    gv = tuple(-k_v * a for a in (P + x * z2, 1.0 + x * z3, x, x * x, x * y))
    b = (0.0, 1.0, x, x * x, x * y)
    return gu, gv, b


def w_step(s: State, refs, k_u, k_v, h):
    """One ROS34PW2 step of size h of (1) under the tracking law (13)-(14).

    ``refs[q]`` holds the reference values at t + C_STAGE[q] h. Returns the new state and the
    stage controls [(u_q, v_q)] (the first are the controls at the step's start)."""
    gu, gv, b = _channels(s, refs[0], k_u, k_v)
    hg = h * GAMMA
    dot = lambda p, q: sum(pi * qi for pi, qi in zip(p, q))  # noqa: E731
    # V^T U = [[gu . e1, gu . b], [gv . e1, gv . b]], and the 2x2 inverse of I - h gamma V^T U
    m11, m12 = 1.0 - hg * gu[0], -hg * dot(gu, b)
    m21, m22 = -hg * gv[0], 1.0 - hg * dot(gv, b)
    det = m11 * m22 - m12 * m21
    i11, i12, i21, i22 = m22 / det, -m12 / det, -m21 / det, m11 / det

    def solve(r):
        p, q = dot(gu, r), dot(gv, r)
        q1, q2 = hg * (i11 * p + i12 * q), hg * (i21 * p + i22 * q)
        return tuple(ri + q1 * e + q2 * bi for ri, e, bi in zip(r, (1.0, 0.0, 0.0, 0.0, 0.0), b))

    us, ctrls = [], []
    for i in range(len(M_T)):
        yi = State(*(si + sum(a * uj[k] for a, uj in zip(A_T[i], us) if a != 0.0) for k, si in enumerate(s)))
        u, v = tracking_law(yi, refs[i], k_u, k_v)
        ctrls.append((u, v))
        f = vector_field(yi, u, v)
        r = tuple(
            hg * fk + GAMMA * sum(cij * uj[k] for cij, uj in zip(C_T[i], us) if cij != 0.0)
            for k, fk in enumerate(f)
        )
        us.append(solve(r))
    new = State(*(si + sum(mi * ui[k] for mi, ui in zip(M_T, us) if mi != 0.0) for k, si in enumerate(s)))
    return new, ctrls


def explicit_rate(s: State, v):
    """A bound on the part R of the Jacobian the step treats explicitly: |v| max(1, 2|x|, |x| + |y|)
    (its infinity norm)."""
    import jax.numpy as jnp

    ax, ay = jnp.abs(s.x), jnp.abs(s.y)
    return jnp.abs(v) * jnp.maximum(jnp.maximum(1.0, 2.0 * ax), ax + ay)
