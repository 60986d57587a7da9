"""Regulator parameters as a pytree of arrays, the paper's values, and the shared step grid."""

from __future__ import annotations

import math
from typing import NamedTuple

from ._types import Real

# The paper's Section IV values, eq. (18), and its initial condition.
PAPER_VALUES = {"k_u": 3.0, "k_v": 4.0, "M": 1.5, "T": 6.0, "eps": 0.05}
"""The paper's parameter values (18): gains k_u = 3, k_v = 4, amplitude M = 1.5, period T = 6 s,
switch radius eps = 0.05."""
PAPER_X0 = (0.0, 0.0, 0.0, -1.0, 1.0)
"""The initial condition of the paper's Section IV, (x, y, z1, z2, z3) = (0, 0, 0, -1, 1)."""
GAINS = ("k_u", "k_v", "M", "T")
"""The regulator's tunable parameters (eps is the goal, not a gain): the axes of a sweep's grid
(GRID_KEYS), the parameters a gradient is taken over and a tuning run moves (THETA)."""

# dt must leave at least this many steps in one period of the reference: the reference has kinks at
# multiples of T/2, and fewer steps per period stop resolving it at all.
MIN_STEPS_PER_PERIOD = 16


class Params(NamedTuple):
    """Gains (k_u, k_v), virtual-trajectory amplitude M and period T, and switch radius eps.

    A NamedTuple is a pytree: every field is traced under jit, vmapped and differentiable.
    Fields may be Python floats or arrays of any broadcast-compatible shapes.
    """

    k_u: Real = PAPER_VALUES["k_u"]
    k_v: Real = PAPER_VALUES["k_v"]
    M: Real = PAPER_VALUES["M"]
    T: Real = PAPER_VALUES["T"]
    eps: Real = PAPER_VALUES["eps"]


def params(k_u=None, k_v=None, M=None, T=None, eps=None) -> Params:
    """Build :class:`Params`, the paper's values (18) standing in for any field not given."""
    given = {"k_u": k_u, "k_v": k_v, "M": M, "T": T, "eps": eps}
    return Params(**{k: (PAPER_VALUES[k] if v is None else v) for k, v in given.items()})


def steps_per_period(T_max: float, dt: float) -> int:
    """The shared number of steps per period: even (so T/2 lands on the grid, where the paper's
    reference has its kinks) and fine enough that T_max / n <= dt."""
    return 2 * max(MIN_STEPS_PER_PERIOD // 2, math.ceil(T_max / (2.0 * dt) - 1e-9))
