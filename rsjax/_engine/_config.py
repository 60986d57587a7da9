"""The engine's one static configuration, and the fixed-step stepper's lane and constants (each field
declared once, with its dtype and initial value: rsjax._engine._layout.Field)."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

from .._model import State
from .._options import STIFF_LIMIT, Options
from .._reference import PAPER, Reference
from .._status import Status
from .._types import Real
from ._layout import field

# the statuses as the engine writes them into its int8 lanes (the members themselves: an IntEnum)
RUNNING, CONVERGED, FAILED, NOT_CONVERGED = Status  # the four members, in their order


@dataclasses.dataclass(frozen=True)
class EngineConfig:
    """Everything static about a run: changing any of these compiles anew; nothing else does. The
    defaults of the fields that Options has are Options' own (rsjax._options, their one home).
    ``stepper``: "fixed" (the method's steps on a grid shared by the batch) or "pair" (per-lane
    adaptive steps of an embedded pair); the fields that one stepper does not read are ignored by
    it."""

    stepper: str = "fixed"
    method: str = Options.method
    pair: str = Options.pair
    reference: Reference = PAPER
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
    stiff_limit: float = STIFF_LIMIT
    # substeps per step before a lane is declared failed
    max_substeps: int = 200_000
    # attempts of the adaptive path before a lane is declared failed (it makes no progress)
    max_attempts: int = 2_000_000
    # V above V(0) (1 + v_rtol) flags a diverging lane
    v_rtol: float = Options.v_rtol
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

    @classmethod
    def of(cls, options: Options, reference: Reference, stepper: str = "fixed", **more) -> EngineConfig:
        """The configuration of a simulate call's Options."""
        return cls(
            stepper=stepper,
            method=options.method,
            pair=options.pair,
            reference=reference,
            record_periods=options.record_periods,
            store_every=options.store_every,
            # even: the fast kernel takes its steps in pairs (one chunk rounded up by a step)
            segment=options.chunk + options.chunk % 2,
            block=options.block,
            dtype=options.dtype,
            stiff_limit=STIFF_LIMIT if options.stiff_limit is None else float(options.stiff_limit),
            v_rtol=options.v_rtol,
            records=options.records,
            shared=options.share_params,
            **more,
        )


def _x0(st):
    return st.x0


class Lane(NamedTuple):
    """What a lane of the fixed-step stepper carries from step to step: each field with its kind
    and initial value (rsjax._engine._layout.Field)."""

    s: State = field("state", _x0)
    status: Real = field("i8", lambda st: np.where(st.inside, CONVERGED, RUNNING))
    # the step in which |x^| fell below eps (or the lane failed), -1 if none (-2: it started inside)
    hit_k: Real = field("i32", lambda st: np.where(st.inside, -2, -1))
    n2max: Real = field("f", lambda st: st.n2)
    peak_u: Real = field("f")
    peak_v: Real = field("f")
    effort: Real = field("f")
    careful: Real = field("bool", False)  # this chunk saw a stiff step, or one within reach of the ball
    hit_t0: Real = field("f")  # where in step hit_k the substep that entered starts (0: the whole step)
    hit_h: Real = field("f")  # that substep's size (0: the whole step, h)
    hit_w: Real = field("bool", False)  # that substep was a W step (rsjax._rosenbrock)
    w_used: Real = field("bool", False)  # the lane took a W step somewhere (its error is then of order 3)
    prior: Real = field("f", np.inf)  # the lowest earlier local minimum of |x^|^2 outside the ball
    g_prev: Real = field("f", np.inf)  # |x^|^2 and its slope at the start of the step before
    d_prev: Real = field("f")
    # the state at the start of the step before, and the effort there: a lane whose step before
    # dipped into the ball goes back to them (the fast kernel)
    s_prev: State = field("state", _x0)
    effort_prev: Real = field("f")


# the Const fields that are scalars when every lane has the same parameters
SHARED = ("k_u", "k_v", "M", "T", "eps2", "h", "nsteps")


class Const(NamedTuple):
    """What a lane keeps constant (given by the run)."""

    k_u: Real = field("f")
    k_v: Real = field("f")
    M: Real = field("f")
    T: Real = field("f")
    eps2: Real = field("f")
    h: Real = field("f")
    nsteps: Real = field("i32")  # steps to the horizon for this lane
    vmax: Real = field("f")  # largest V accepted before the lane is declared diverging


def active(lane: Lane, c: Const, k) -> Real:
    """Lanes still running and short of their horizon at step k."""
    return (lane.status == RUNNING) & (k < c.nsteps)
