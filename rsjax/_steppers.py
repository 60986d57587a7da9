"""Fixed-step explicit Runge-Kutta steps of the tracking closed loop, for ONE trajectory.

The step takes the reference values at each stage from its caller, so a batched caller can evaluate
the reference once per step for all trajectories that share a time grid.
"""

from __future__ import annotations

from typing import NamedTuple

from ._laws import tracking_law
from ._model import State, vector_field
from ._reference import Reference, reference_values


class Tableau(NamedTuple):
    c: tuple
    a: tuple
    b: tuple
    order: int


TABLEAUX = {
    "rk4": Tableau(
        (0.0, 0.5, 0.5, 1.0), ((), (0.5,), (0.0, 0.5), (0.0, 0.0, 1.0)), (1 / 6, 1 / 3, 1 / 3, 1 / 6), 4
    ),
    "heun": Tableau((0.0, 1.0), ((), (1.0,)), (0.5, 0.5), 2),
    "euler": Tableau((0.0,), ((),), (1.0,), 1),
}
METHODS = tuple(TABLEAUX)


def _identity(a):
    return a


def _combine(s: State, h, coeffs, ks) -> State:
    terms = [(c, k) for c, k in zip(coeffs, ks) if c != 0.0]
    if not terms:
        return s
    return State(*(si + h * sum(c * k[i] for c, k in terms) for i, si in enumerate(s)))


def rk_stages(tab: Tableau, s: State, refs, k_u, k_v, h, mark=_identity):
    """One step of size h of (1) under the tracking law (13)-(14), with its stage slopes.

    ``refs[q]`` holds the reference values at the time of stage q. Returns the new state, the
    stage controls [(u_q, v_q)] and the stage slopes [f_q]. ``mark`` is applied to each stage's
    (state, u, v); the engine passes a barrier that makes XLA compute them once instead of fusing
    them into every consumer.
    """
    ks, ctrls = [], []
    for q in range(len(tab.c)):
        sq = _combine(s, h, tab.a[q], ks)
        u, v = tracking_law(sq, refs[q], k_u, k_v)
        sq, u, v = mark((sq, u, v)) if q else (sq,) + tuple(mark((u, v)))
        ctrls.append((u, v))
        ks.append(vector_field(sq, u, v))
    return _combine(s, h, tab.b, ks), ctrls, ks


def rk_step(tab: Tableau, s: State, refs, k_u, k_v, h, mark=_identity):
    """One step of size h of (1) under the tracking law (13)-(14): (new state, stage controls)."""
    new, ctrls, _ = rk_stages(tab, s, refs, k_u, k_v, h, mark)
    return new, ctrls


def step(s: State, t, h, params, reference: Reference, method: str = "rk4"):
    """One plain step of the tracking closed loop at time t, for one trajectory: a pure function to
    vmap or differentiate. Returns (new_state, stage_controls)."""
    tab = TABLEAUX[method]
    refs = [reference_values(reference, t + c * h, params.M, params.T) for c in tab.c]
    return rk_step(tab, s, refs, params.k_u, params.k_v, h)


def effort_increment(tab: Tableau, ctrls, h):
    """The step's quadrature of (u^2 + v^2) dt with the method's own weights (as if the effort were
    one more state of the ODE)."""
    return h * sum(b * (u * u + v * v) for b, (u, v) in zip(tab.b, ctrls))


def hermite(sa: State, fa: State, sb: State, fb: State, hs, th) -> State:
    """The cubic Hermite interpolant through (sa, fa) and (sb, fb) on a step of size hs, at the
    fraction th of the step."""
    h00 = (1 + 2 * th) * (1 - th) ** 2
    h10 = th * (1 - th) ** 2
    h01 = th * th * (3 - 2 * th)
    h11 = th * th * (th - 1)
    return State(*(h00 * a + h10 * hs * da + h01 * b + h11 * hs * db for a, da, b, db in zip(sa, fa, sb, fb)))
