"""simulate(): validate and convert outside jit, batch by one rule, run the engine, return a Solution.

Batching rule. ``initial_state`` has shape (*B_x, 5); each field of ``params`` has shape B_i.
- ``product=False`` (broadcast): B_x and all B_i broadcast together to the batch shape B.
- ``product=True`` (cartesian): B = B_x + broadcast(B_i), every initial condition meets every
  parameter setting.
Every output then has the batch shape B in front (``final_state`` is (*B, 5)).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
from collections.abc import Callable

import numpy as np

from . import _checks, _engine
from ._options import DT, TF, Options
from ._params import Params, steps_per_period
from ._reference import PAPER, REFERENCES, Reference
from ._solution import Solution

log = logging.getLogger("rsjax")


def resolve_reference(reference) -> Reference:
    if isinstance(reference, Reference):
        return reference
    if isinstance(reference, str) and reference in REFERENCES:
        return REFERENCES[reference]
    raise ValueError(
        f"reference: must be an rsjax.Reference or one of {', '.join(REFERENCES)}, got {reference!r}"
    )


def batch_shape(x0: np.ndarray, p: Params, product: bool) -> tuple:
    pshape = np.broadcast_shapes(*(a.shape for a in p))
    try:
        return x0.shape[:-1] + pshape if product else np.broadcast_shapes(x0.shape[:-1], pshape)
    except ValueError:
        raise ValueError(
            f"initial_state: batch shape {x0.shape[:-1]} does not broadcast with the "
            f"parameter shape {pshape} (use product=True for a cartesian product)"
        ) from None


PIECE = 1 << 15  # lanes per engine run: many kernel calls' worth, few enough to show progress


def _run_pieces(cfg, flat_x, flat_p, n_p, tf, options, progress):
    """The engine over the batch in runs of at most PIECE lanes (the host's lanes of one run, and a
    progress bar over them). Lanes are independent, so this changes no result, provided every
    piece takes the same path: parameters are passed as scalars only where the whole batch shares
    them."""
    n = len(flat_x)
    if n <= PIECE:
        return _engine.run(cfg, flat_x, Params(**flat_p), n_p, tf, options.devices)
    from tqdm import tqdm

    prm = Params(**flat_p)
    shared = cfg.shared and all(np.all(a == a[0]) for a in prm)
    cfg = dataclasses.replace(cfg, shared=bool(shared))
    parts = []
    with tqdm(
        total=n, unit="traj", unit_scale=True, desc="simulate", disable=not progress, dynamic_ncols=True
    ) as bar:
        for lo in range(0, n, PIECE):
            sl = slice(lo, min(lo + PIECE, n))
            parts.append(
                _engine.run(cfg, flat_x[sl], Params(*(a[sl] for a in prm)), n_p, tf, options.devices)
            )
            bar.update(sl.stop - sl.start)
    return _engine.EngineResult.concat(parts)


@dataclasses.dataclass(frozen=True, eq=False)
class SimulationPlan:
    """What a simulate call will do, worked out before anything compiles (rsjax.plan_simulation):
    every input checked, the step grid, the work and the memory. ``run()`` then does it."""

    trajectories: int
    batch_shape: tuple
    tf: float
    dt: float | None  # with tol: None until run (the step is chosen per trajectory)
    tol: float | None
    steps_per_period: int | None
    steps_max: int  # steps of the longest trajectory (with tol: at the finest step)
    memory_bytes: float  # the estimate the run was checked against
    devices: int
    device_calls: int
    stored_states: int  # per trajectory
    recorded_periods: int
    _run: Callable[[bool], Solution] | None = dataclasses.field(repr=False, default=None)

    def to_dict(self) -> dict:
        return {
            f.name: getattr(self, f.name) for f in dataclasses.fields(self) if not f.name.startswith("_")
        } | {"batch_shape": list(self.batch_shape)}

    def run(self, progress: bool = False) -> Solution:
        assert self._run is not None, "a SimulationPlan is made by plan_simulation"
        return self._run(progress)


def plan_simulation(
    initial_state,
    params: Params | None = None,
    *,
    tf: float = TF,
    dt: float | None = None,
    tol: float | None = None,
    reference: Reference | str = PAPER,
    options: Options | dict | None = None,
    product: bool = False,
) -> SimulationPlan:
    """Check everything simulate would be given and plan the run, compiling nothing: the step grid,
    the steps, the device calls and the memory, refused (ValueError naming the parameter, with the
    estimate) where it cannot fit this machine's memory or the engine's int32 step counter."""
    options = Options() if options is None else Options.from_dict(options)
    x0 = _checks.initial_state(initial_state)
    p = _checks.params(params)
    ref = resolve_reference(reference)
    _checks.boolean("product", product)
    n_dev = _devices(options)
    tol, tf, dt = _step_choice(options, p, tf, dt, tol)
    shape = batch_shape(x0, p, product)
    n = int(np.prod(shape))
    # the flat arrays below are the first allocation: bound them before making them
    _checks.memory("initial_state", 3.0 * 8 * 64 * n, f"{n} trajectories")
    flat_x, flat_p = _flatten(x0, p, shape, product)
    n_p, steps_max = (
        _grid(options, flat_p, tf, dt) if tol is None else (None, _engine.EngineConfig.max_attempts)
    )
    store_every = options.store_every
    n_store = int(math.ceil(steps_max / store_every)) if store_every else 0
    cfg = _engine.EngineConfig.of(options, ref, "fixed" if tol is None else "pair", n_store=n_store)
    nbytes = _memory(cfg, options, n, n_dev, tf)

    run = functools.partial(
        _execute,
        cfg=cfg,
        flat_x=flat_x,
        flat_p=flat_p,
        n_p=n_p,
        tf=tf,
        dt=dt,
        tol=tol,
        options=options,
        shape=shape,
        ref=ref,
        product=product,
        ic_ndim=x0.ndim - 1,
    )

    plan = SimulationPlan(
        trajectories=n,
        batch_shape=shape,
        tf=tf,
        dt=dt,
        tol=tol,
        steps_per_period=n_p,
        steps_max=steps_max,
        memory_bytes=nbytes,
        devices=options.devices or n_dev,
        device_calls=-(-n // PIECE) if tol is None else 0,
        stored_states=n_store,
        recorded_periods=options.record_periods,
        _run=run,
    )
    log.debug("plan: %s", plan.to_dict())
    return plan


def _devices(options: Options) -> int:
    """The local devices there are, checked against what the options ask for."""
    import jax

    n_dev = len(jax.devices())
    if options.devices is not None and options.devices > n_dev:
        raise ValueError(
            f"devices: {options.devices} asked, {n_dev} available "
            "(rsjax.use_all_cores(n) before any JAX work makes n)"
        )
    return n_dev


def _grid(options: Options, flat_p: dict, tf: float, dt) -> tuple[int, int]:
    """The fixed step's shared steps per period and the longest lane's steps, checked."""
    assert dt is not None  # _step_choice gives dt where there is no tol
    n_p = options.steps_per_period or steps_per_period(float(flat_p["T"].max()), dt)
    # the shortest T steps at T / n_p, which can be well below dt where the periods differ
    _checks.step_count(tf, float(flat_p["T"].min()) / n_p)
    return n_p, int(math.ceil(tf * n_p / float(flat_p["T"].min())))


def _memory(cfg, options: Options, n: int, n_dev: int, tf: float) -> float:
    """The run's memory estimate (refused where it cannot fit): the lanes of every trajectory and
    one kernel call's buffers, stored states included."""
    call_lanes = _engine.size_of("fast", cfg) * (options.devices or n_dev)
    return _checks.simulation_memory(
        n,
        n_store=cfg.n_store,
        record_periods=options.record_periods,
        call_lanes=call_lanes,
        call_store_slots=_engine.store_slots(cfg),
        store_every=options.store_every,
        tf=tf,
    )


def _step_choice(options: Options, p: Params, tf, dt, tol):
    """dt or tol, checked with the horizon: returns (tol, tf, dt)."""
    tol = _checks.step(dt, tol, T=p.T, method=options.method)
    if tol is None:
        tf, dt = _checks.times(tf, DT if dt is None else dt, p.T)
        return None, tf, dt
    if options.store_every:
        raise ValueError("store_every: a stored trajectory needs one step for the batch; use dt, not tol")
    if options.steps_per_period is not None:
        raise ValueError("steps_per_period: fixes the step; use dt, not tol")
    tf = _checks.positive_scalar("tf", tf)
    # the adaptive path chooses its own steps; even at its longest the horizon must leave the
    # int32 counters room (the most attempts a trajectory may take is EngineConfig.max_attempts)
    _checks.step_count(tf, _engine.H_MAX * float(np.min(p.T)), name="tol")
    return tol, tf, dt


def _flatten(x0: np.ndarray, p: Params, shape: tuple, product: bool):
    """The batch as flat (n, 5) initial states and flat float64 parameter arrays (broadcast views,
    no copy until the astype); with ``product`` the parameters' axes follow the states'."""
    if product:
        nx = len(x0.shape) - 1
        pb = [np.broadcast_to(a, np.broadcast_shapes(*(q.shape for q in p)))[(None,) * nx] for a in p]
        xb = x0.reshape(x0.shape[:-1] + (1,) * (len(shape) - nx) + (5,))
    else:
        pb, xb = list(p), x0
    flat_x = np.broadcast_to(xb, shape + (5,)).reshape(-1, 5)
    flat_p = {
        name: np.broadcast_to(a, shape).reshape(-1).astype(np.float64) for name, a in zip(Params._fields, pb)
    }
    return flat_x, flat_p


def _execute(progress, *, cfg, flat_x, flat_p, n_p, tf, dt, tol, options, shape, ref, product, ic_ndim):
    """A plan's run: the engine over the flat batch (with dt: its pieces, then the near-miss
    recheck; with tol: the adaptive path and its certificate), and the Solution
    in the batch's shape."""
    dt_used, n_p_used = dt, n_p
    if tol is None:
        first = _run_pieces(cfg, flat_x, flat_p, n_p, tf, options, progress)
        run = _engine.certify_fixed(cfg, flat_x, Params(**flat_p), first, tf, options)
        extra = dict(refined=int(run.refined.sum()), refined_unverified=int(run.result.unverified.sum()))
    else:
        run = _engine.run_tol(cfg, flat_x, Params(**flat_p), tf, tol, options)
        res, n = run.result, len(flat_x)
        dt_used, n_p_used = (float(np.max(res.step)) if n else 0.0), None
        with np.errstate(invalid="ignore", divide="ignore"):
            t_end = np.where(np.isnan(res.hitting_time), tf, res.hitting_time)
            mean_step = np.where(res.steps > 0, t_end / np.maximum(res.steps, 1), np.nan)
        extra = dict(
            tol=tol,
            dt_min=float(np.nanmin(mean_step)) if np.any(np.isfinite(mean_step)) else 0.0,
            tol_halvings=int((run.refined > 0).sum()),
            tol_unverified=int(res.unverified.sum()),
            # accepted steps per trajectory: of the reported run, and of every run the certificate
            # took (the coarser run and the refinements)
            tol_steps=float(np.mean(res.steps)) if n else 0.0,
            tol_steps_all=float(np.mean(run.steps_all)) if n else 0.0,
        )
    config = dict(
        dataclasses.asdict(options),
        tf=tf,
        dt=dt_used,
        steps_per_period=n_p_used,
        store_every=options.store_every,
        stiff_limit=cfg.stiff_limit if tol is None else None,
        reference=ref.name,
        product=product,
        ic_ndim=ic_ndim,
        **extra,
    )
    return Solution.from_engine(
        run.result,
        flat_x,
        flat_p,
        shape,
        config,
        ref,
        options=options,
        tf=tf,
        dt=dt_used,
        tol=tol,
        steps_per_period=n_p_used,
        rerun=functools.partial(simulate, tf=tf, reference=ref),
    )


def simulate(
    initial_state,
    params: Params | None = None,
    *,
    tf: float = TF,
    dt: float | None = None,
    tol: float | None = None,
    reference: Reference | str = PAPER,
    options: Options | dict | None = None,
    product: bool = False,
    progress: bool = False,
) -> Solution:
    """Simulate the closed loop (1) + (16)-(17) from ``initial_state`` with ``params``.

    Returns a :class:`Solution` with, per trajectory, the hitting time of the eps-ball (located inside
    the step), a status (converged / not_converged / failed), the state where it stops, max |x^|,
    peak |u| and |v|, the control effort and |x^(kT)| at the first period boundaries.
    All validation happens first (plan_simulation), before anything is compiled; bad input raises
    ValueError naming the parameter. ``options``: an Options, or a dict of its fields.

    The step: ``dt`` (default 0.01 s; each trajectory steps at T / n_p <= dt, n_p shared by the
    batch), or ``tol`` (seconds): each trajectory takes its own adaptive steps (Dormand-Prince
    8(5,3) with PI control, or the pair Options.pair names), certified by a second run at a coarser
    tolerance, so that its hitting time is within tol of the exact solution's or it is flagged
    ``near_miss``. ``config["dt"]`` then holds the largest step taken, ``config["tol_halvings"]``
    how many trajectories were refined at a finer tolerance.

    A batch of more than PIECE trajectories runs as several device calls of PIECE lanes each (one
    compiled engine; the results are the same as in one call); ``progress`` shows a tqdm bar over
    them on stderr.
    """
    return plan_simulation(
        initial_state, params, tf=tf, dt=dt, tol=tol, reference=reference, options=options, product=product
    ).run(progress)
