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
from ._layout import Field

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
            segment=options.chunk,
            block=options.block,
            dtype=options.dtype,
            stiff_limit=STIFF_LIMIT if options.stiff_limit is None else float(options.stiff_limit),
            v_rtol=options.v_rtol,
            records=options.records,
            shared=options.share_params,
            **more,
        )


class Lane(NamedTuple):
    """What a lane of the fixed-step stepper carries from step to step."""

    s: State
    status: Real  # int8: RUNNING, CONVERGED, FAILED
    hit_k: Real  # int32: the step in which |x^| fell below eps (or the lane failed), -1 if none
    n2max: Real
    peak_u: Real
    peak_v: Real
    effort: Real
    careful: Real  # bool: this chunk saw a stiff step, or a step within reach of the ball
    hit_t0: Real  # where in step hit_k the substep that entered the ball starts (0: the whole step)
    hit_h: Real  # that substep's size (0: the whole step, h)
    hit_w: Real  # bool: that substep was a W step (rsjax._rosenbrock)
    w_used: Real  # bool: the lane took a W step somewhere (its error is then of order 3)
    prior: Real  # the lowest earlier local minimum of |x^|^2 that stayed outside the ball
    g_prev: Real  # |x^|^2 and its slope at the start of the step before (+inf, 0 when none)
    d_prev: Real
    s_prev: State  # the state at the start of the step before, and the effort there: a lane whose
    effort_prev: Real  # step before dipped into the ball goes back to them (the fast kernel)


LANE = dict(
    s=Field("state", lambda st: st.x0),
    status=Field("i8", lambda st: np.where(st.inside, CONVERGED, RUNNING)),
    hit_k=Field("i32", lambda st: np.where(st.inside, -2, -1)),
    n2max=Field("f", lambda st: st.n2),
    peak_u=Field("f"),
    peak_v=Field("f"),
    effort=Field("f"),
    careful=Field("bool", False),
    hit_t0=Field("f"),
    hit_h=Field("f"),
    hit_w=Field("bool", False),
    w_used=Field("bool", False),
    prior=Field("f", np.inf),
    g_prev=Field("f", np.inf),
    d_prev=Field("f"),
    s_prev=Field("state", lambda st: st.x0),
    effort_prev=Field("f"),
)

# the Const fields that are scalars when every lane has the same parameters
SHARED = ("k_u", "k_v", "M", "T", "eps2", "h", "nsteps")


class Const(NamedTuple):
    k_u: Real
    k_v: Real
    M: Real
    T: Real
    eps2: Real
    h: Real
    nsteps: Real  # int32: steps to the horizon for this lane
    vmax: Real  # largest V accepted before the lane is declared diverging


CONST = {name: Field("i32" if name == "nsteps" else "f") for name in Const._fields}


def active(lane: Lane, c: Const, k) -> Real:
    """Lanes still running and short of their horizon at step k."""
    return (lane.status == RUNNING) & (k < c.nsteps)
