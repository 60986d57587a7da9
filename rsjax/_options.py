"""Options: how simulate integrates. Every field is static (changing one compiles anew) and is
checked when the Options are made."""

from __future__ import annotations

import dataclasses

from . import _checks
from ._margins import WINDOW
from ._params import MIN_STEPS_PER_PERIOD
from ._steppers import METHODS

DTYPES = ("float64", "float32")
# The one home of each default the entries share (as python-control's config.defaults): every
# signature names these, none writes the number again (tests/test_options.py holds it).
TF = 600.0  # s: the horizon of simulate, settle, landscapes, gradients and the verdicts of tune
DT = 0.01  # s: the fixed step where neither dt nor tol is given
# a metric's cap on the stiffness bound times h (rsjax.metric, gradient): the fixed-step rule
METRIC_STIFF_LIMIT = 1.0
# tune's: its grid is refined (halved) past it, and RK4 is stable to 2.78 times the bound
TUNE_STIFF_LIMIT = 2.5
TUNE_HORIZON = 150.0  # s: the optimiser's rollout
TUNE_DT = 0.02  # s: the optimiser's largest step
# Options.stiff_limit's default (the fixed-step engine's careful path; simulate(tol=) steps on the
# adaptive path, whose step-size control keeps the pair stable, and reads no stiff_limit)
STIFF_LIMIT = 1.0
PAIRS = ("dop853", "dopri5")


# the largest tol_kappa the certificate holds at (the Options docstring says why)
TOL_KAPPA_MAX = 3e-3


@dataclasses.dataclass(frozen=True)
class Options:
    """How to integrate. All fields are static: changing one compiles anew, changing parameter
    values or initial conditions never does.

    method: "rk4" (default), "heun" (order 2) or "euler" (order 1).
    dtype: "float64" (default) or "float32".
    record_periods: how many period boundaries kT to record |x^(kT)| at.
    store_every: keep every m-th state (0, the default: keep none, so memory stays
        O(trajectories)). Storing changes no other result. Solution.plot() needs none: where none
        was kept it reruns the one trajectory it draws with storing (Solution.with_trajectory).
    stiff_limit: a step whose stiffness bound times the step exceeds this goes to the careful path
        (default None: 1.0; RK4 is stable to 2.78 and the bound is an upper bound of the spectral
        radius). Only dt uses it: with tol the adaptive path's step-size control keeps its steps
        stable.
    chunk: the most steps in one segment, the engine's unit of work: after each, finished lanes
        drop out and the lanes the fast kernel flagged rerun the segment on the careful kernels
        (segments also end on period boundaries).
    block: lanes the fast kernel steps together through a segment; blocks with no lane to step
        are skipped (the scheduler puts those lanes first).
    steps_per_period: force the shared number of steps per period (default: from dt and max T).
    devices: how many local devices to shard the batch over (default: all).
    records: track max |x^|, peak |u| and |v| and the control effort on every step (default). With
        False only what the hitting times need is computed (faster: `rsjax bench` compares
        rsjax-float64 with rsjax-float64-all-records); those four come back NaN, never numbers.
    near_miss_margin: the relative margin delta of Solution.near_miss: a hitting time is flagged
        ill-conditioned where the dip that entered went less than delta * eps below eps, or an
        earlier approach came within delta * eps of it. The minima of |x^| shrink by about 2.3% per
        half-period at the paper's point, so about 2 delta / 2.3% of trajectories are flagged.
        It must exceed the integration's relative error in |x^| near eps (simulate's tol checks
        the step against it).
    pair: the embedded pair of simulate(tol=): "dop853" (Dormand and Prince's 8(5,3), default)
        or "dopri5" (their 5(4)).
    v_rtol: a trajectory whose V (Section II) rises above V(0) (1 + v_rtol) has diverged: it is
        marked failed (V never rises along the exact solution; truncation error stays far below).
    pad_to: removed; any value but None is refused.
    tol_kappa, tol_ratio, tol_power, tol_refinements, certificate_safety, screen: the certificate
        of a hitting time (the defaults are what rsjax is tested with; see the reliability page).
        tol_kappa is at most its default, 3e-3: looser answers can share an error with the second
        run that their difference does not show (at tol 1e-6, tol_kappa 3e-2 let hitting times
        through 3.6 tol off, entries within 0.02 s of a half period).
        With tol, each trajectory is run at the relative tolerance tol_kappa * tol and again
        tol_ratio times coarser; the error is taken to fall at least as the tolerance to the power
        tol_power, and a trajectory whose answer the two runs cannot vouch for (by the factor
        certificate_safety) is run again tol_ratio times finer, up to tol_refinements times, then
        flagged. With dt, the trajectories whose smallest margin lies below near_miss_margin +
        screen (h / T)^p are checked against a second opinion from the pair.
    share_params: where every trajectory has the same k_u, k_v, M, T and eps, pass them to the
        engine as scalars (default; fewer loads per step). False keeps one compiled path for every
        batch, so results do not depend on how a batch is split (rsjax sweep uses this).
    """

    method: str = "rk4"
    dtype: str = "float64"
    record_periods: int = 32
    store_every: int = 0
    stiff_limit: float | None = None
    chunk: int = 1024
    block: int = 512
    steps_per_period: int | None = None
    devices: int | None = None
    records: bool = True
    share_params: bool = True
    near_miss_margin: float = 1e-4
    pair: str = "dop853"
    v_rtol: float = 1e-3
    tol_kappa: float = TOL_KAPPA_MAX
    tol_ratio: float = 10.0
    tol_power: float = 0.5
    tol_refinements: int = 4
    certificate_safety: float = 2.0
    screen: float = 3e6
    pad_to: int | None = None

    def __post_init__(self):
        _checks.choice("method", self.method, METHODS)
        _checks.choice("dtype", self.dtype, DTYPES)
        _checks.integer("record_periods", self.record_periods, minimum=0)
        _checks.integer("store_every", self.store_every, minimum=0)
        for name in ("chunk", "block"):
            _checks.integer(name, getattr(self, name))
        if self.block & (self.block - 1):
            # the fast kernel's sizes are powers of two: its blocks must tile them
            raise ValueError(f"block: must be a power of two, got {self.block}")
        if self.stiff_limit is not None:
            # RK4 is stable to 2.78 times the spectral radius, which the bound bounds
            _checks.number_in("stiff_limit", self.stiff_limit, 0.0, 2.5, lo_open=True, hi_open=False)
        if self.steps_per_period is not None:
            n = _checks.integer("steps_per_period", self.steps_per_period, minimum=MIN_STEPS_PER_PERIOD)
            if n % 2:
                raise ValueError(f"steps_per_period: must be even (T/2 on the grid), got {n}")
        if self.devices is not None:
            _checks.integer("devices", self.devices)
        # approaches are measured within WINDOW of eps, so the margin must lie inside it
        _checks.number_in("near_miss_margin", self.near_miss_margin, 0.0, WINDOW)
        for name in ("records", "share_params"):
            _checks.boolean(name, getattr(self, name))
        _checks.choice("pair", self.pair, PAIRS)
        _checks.number_in("v_rtol", self.v_rtol, 0.0, 1.0, lo_open=True, hi_open=False)
        _checks.number_in("tol_kappa", self.tol_kappa, 0.0, TOL_KAPPA_MAX, lo_open=True, hi_open=False)
        _checks.number_in("tol_ratio", self.tol_ratio, 1.0, 1e3, lo_open=True, hi_open=False)
        _checks.number_in("tol_power", self.tol_power, 0.0, 1.0, lo_open=True, hi_open=False)
        _checks.integer("tol_refinements", self.tol_refinements, minimum=0)
        _checks.number_in("certificate_safety", self.certificate_safety, 1.0, 100.0, hi_open=False)
        _checks.number_in("screen", self.screen, 0.0, 1e12, hi_open=False)
        if self.pad_to is not None:
            raise ValueError(
                "pad_to: removed (it did nothing: every batch shares the engine's fixed kernel "
                f"sizes, so nothing is padded on the host); leave it out, got {self.pad_to!r}"
            )

    @classmethod
    def from_dict(cls, d) -> Options:
        """Options from a dict of its fields (an Options passes through); an unknown key is a
        ValueError naming it."""
        if isinstance(d, cls):
            return d
        if not isinstance(d, dict):
            raise ValueError(
                f"options: expected rsjax.Options or a dict of its fields, got {type(d).__name__}"
            )
        fields = {f.name for f in dataclasses.fields(cls)}
        for k in d:
            if k not in fields:
                raise ValueError(f"options.{k}: unknown option (use {', '.join(sorted(fields))})")
        return cls(**d)
