"""Embedded Runge-Kutta pairs as data: the tableau of the propagated solution, the weights of its
error estimate and the orders the step-size controller needs. The adaptive path
(rsjax._engine._adaptive) reads nothing else of a pair."""

from __future__ import annotations

from typing import NamedTuple


class Pair(NamedTuple):
    """An explicit embedded pair. ``a[q]`` holds the coefficients of stage q on the stages before
    it; ``b`` the weights of the propagated solution (of order ``order``); ``e`` the weights of the
    difference between it and the embedded one (of order ``est_order``), so that h * sum(e_q k_q)
    estimates the local error. ``fsal``: the last stage is evaluated at the new state, so it is the
    next step's first."""

    name: str
    c: tuple
    a: tuple
    b: tuple
    e: tuple
    order: int
    est_order: int
    fsal: bool


def _diff(b, bhat):
    return tuple(x - y for x, y in zip(b, bhat))


_DP5_B = (35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84, 0.0)
_DP5_BHAT = (5179 / 57600, 0.0, 7571 / 16695, 393 / 640, -92097 / 339200, 187 / 2100, 1 / 40)

DOPRI5 = Pair(
    name="dopri5",
    c=(0.0, 1 / 5, 3 / 10, 4 / 5, 8 / 9, 1.0, 1.0),
    a=(
        (),
        (1 / 5,),
        (3 / 40, 9 / 40),
        (44 / 45, -56 / 15, 32 / 9),
        (19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729),
        (9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656),
        _DP5_B[:6],
    ),
    b=_DP5_B,
    e=_diff(_DP5_B, _DP5_BHAT),
    order=5,
    est_order=4,
    fsal=True,
)
"""Dormand and Prince's 5(4) pair (Hairer, Norsett and Wanner, Table II.5.2), propagating the
fifth-order solution (local extrapolation); its last stage is the next step's first."""

PAIRS = {"dopri5": DOPRI5}
