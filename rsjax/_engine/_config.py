"""The engine's static configuration and the per-lane carry: what compiles, and what each lane holds."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

from .._model import State
from .._options import STIFF_LIMIT, Options
from .._reference import Reference
from .._status import Status

# the statuses as the engine writes them into its int8 lanes (the members themselves: an IntEnum)
RUNNING, CONVERGED, FAILED, NOT_CONVERGED = Status  # the four members, in their order


@dataclasses.dataclass(frozen=True)
class EngineConfig:
    """Everything static about a run: changing any of these compiles anew; nothing else does. The
    defaults of the fields that Options has are Options' own (rsjax._options, their one home)."""

    method: str = Options.method
    reference: Reference | None = None
    # |x^(kT)| recorded for k = 1..record_periods
    record_periods: int = Options.record_periods
    # keep every m-th state for plots (0: none), and how many states that is
    store_every: int = Options.store_every
    n_store: int = 0
    # most steps per kernel call (Options.chunk): the scheduler's unit of work, after which lanes are
    # compacted and routed (segments also end on period boundaries)
    segment: int = Options.chunk
    # lanes the fast kernel steps together through a segment (their state stays in cache); the unit
    # of work skipped when it holds no lane to step
    block: int = Options.block
    # lanes the careful kernels step together (a step costs about the same for 32 lanes as for 256:
    # the cost is per operation)
    careful_block: int = 256
    dtype: str = Options.dtype
    # bound on (stiffness bound) x step; RK4 is stable to 2.78
    stiff_limit: float = STIFF_LIMIT["dt"]
    # substeps per step before a lane is declared failed
    max_substeps: int = 200_000
    # V above V(0) (1 + v_rtol) flags a diverging lane (a blow-up detector: truncation error alone
    # stays far below this)
    v_rtol: float = 1e-3
    # track max |x^|, peak |u|, |v| and the effort (False: only what the hitting times need; those
    # come back NaN)
    records: bool = Options.records
    # where every lane has the same k_u, k_v, M, T, eps, pass them as scalars (lanes_for decides;
    # False: always per-lane arrays)
    shared: bool = Options.share_params
    # bound the stiffness on every step, look for entries between the grid points (False only to
    # measure what each check costs: rsjax bench)
    stiff_check: bool = True
    dip_check: bool = True
    # materialise stage values through conditionals (set by the build: off where XLA's multi-output
    # fusion does that job)
    barriers: bool = True


class Lane(NamedTuple):
    s: State
    status: object  # int8: RUNNING, CONVERGED, FAILED
    hit_k: object  # int32: the step in which |x^| fell below eps (or the lane failed), -1 if none
    n2max: object
    peak_u: object
    peak_v: object
    effort: object
    careful: object  # bool: this chunk saw a stiff step, or a step within reach of the ball
    hit_t0: object  # where in step hit_k the substep that entered the ball starts (0: the whole step)
    hit_h: object  # that substep's size (0: the whole step, h)
    hit_w: object  # bool: that substep was a W step (rsjax._rosenbrock)
    w_used: object  # bool: the lane took a W step somewhere (its error is then of order 3)
    prior: object  # the lowest earlier local minimum of |x^|^2 that stayed outside the ball
    g_prev: object  # |x^|^2 and its slope at the start of the step before (+inf, 0 when none)
    d_prev: object
    s_prev: State  # the state at the start of the step before, and the effort there: a lane whose
    effort_prev: object  # step before dipped into the ball goes back to them (the fast kernel)


# the Const fields that are scalars when every lane has the same parameters
SHARED = ("k_u", "k_v", "M", "T", "eps2", "h", "nsteps")


class Const(NamedTuple):
    k_u: object
    k_v: object
    M: object
    T: object
    eps2: object
    h: object
    nsteps: object  # int32: steps to the horizon for this lane
    vmax: object  # largest V accepted before the lane is declared diverging


def active(lane: Lane, c: Const, k):
    """Lanes still running and short of their horizon at step k."""
    return (lane.status == RUNNING) & (k < c.nsteps)
