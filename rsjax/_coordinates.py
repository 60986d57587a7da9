"""Remark 2: the change of coordinates between the nilpotent approximation of the plate-ball system
used by Oriolo and Vendittelli (zh1..zh5, inputs w1, w2) and system (1), with (v, u) = (w1, w2).

As printed, (x, y, z1, z2, z3) = (zh2, zh1, zh3, 2(zh3 + zh2 zh3), zh4 + zh3 zh1 + zh3^3/6) never
uses zh5 and so is not a change of coordinates, and zh3^3 has the wrong homogeneous weight (6, not
3). The reading implemented here changes two indices: 2(zh5 + zh2 zh3) and zh2^3/6 (docs/errata.md).
Pulling (1) back through it gives a triangular, homogeneous nilpotent system (weights 1,1,2,3,3):
    zh1' = w1, zh2' = w2, zh3' = zh2 w1, zh4' = -zh3 w1 - (zh2^2 / 2) w2, zh5' = -(zh2^2 / 2) w1 - zh3 w2.
"""

from __future__ import annotations

from ._model import State


def from_nilpotent(zh) -> State:
    """(x, y, z1, z2, z3) of system (1) from the nilpotent coordinates zh = (zh1, ..., zh5)."""
    z1h, z2h, z3h, z4h, z5h = zh
    return State(z2h, z1h, z3h, 2.0 * (z5h + z2h * z3h), z4h + z3h * z1h + z2h**3 / 6.0)


def to_nilpotent(s: State):
    """The nilpotent coordinates (zh1, ..., zh5) of a state of (1); the inverse of from_nilpotent."""
    x, y, z1, z2, z3 = s
    return (y, x, z1, z3 - y * z1 - x**3 / 6.0, 0.5 * z2 - x * z1)


def nilpotent_vector_field(zh, w1, w2):
    """The nilpotent system that from_nilpotent maps onto (1) with (v, u) = (w1, w2)."""
    z1h, z2h, z3h, z4h, z5h = zh
    half2 = 0.5 * z2h * z2h
    return (w1, w2, z2h * w1, -z3h * w1 - half2 * w2, -half2 * w1 - z3h * w2)
