"""simulate(): validate and convert outside jit, batch by one rule, run the engine, return a Solution.

Batching rule. ``initial_state`` has shape (*B_x, 5); each field of ``params`` has shape B_i.
- ``product=False`` (broadcast): B_x and all B_i broadcast together to the batch shape B.
- ``product=True`` (cartesian): B = B_x + broadcast(B_i), every initial condition meets every
  parameter setting.
Every output then has the batch shape B in front (``final_state`` is (*B, 5)).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from . import _checks, _engine, _tolerance
from ._params import MIN_STEPS_PER_PERIOD, Params, steps_per_period
from ._reference import PAPER, REFERENCES, Reference
from ._solution import Solution
from ._steppers import METHODS

DTYPES = ("float64", "float32")


@dataclasses.dataclass(frozen=True)
class Options:
    """How to integrate. All fields are static: changing one compiles anew, changing parameter
    values or initial conditions never does.

    method: "rk4" (default), "heun" (order 2) or "euler" (order 1).
    dtype: "float64" (default) or "float32".
    record_periods: how many period boundaries kT to record |x^(kT)| at.
    store_every: keep every m-th state for plots (0: keep none, so memory stays O(trajectories)).
        Default None: batches of at most AUTO_STORE trajectories run with dt keep about
        AUTO_STORE_POINTS states each (Solution.plot works at once), larger ones and tol keep none.
        Storing changes no other result.
    stiff_limit: a step whose stiffness bound times the step exceeds this goes to the careful path
        (default None: 1.0 with dt, 2.0 with tol, whose step doubling checks what the step gives;
        RK4 is stable to 2.78 and the bound is an upper bound of the spectral radius).
    chunk: steps between early-exit and stiffness checks.
    block: lanes stepped together; blocks with no active lane are skipped, and lanes are compacted
        so that active ones fill the leading blocks (smaller blocks follow the active set closer,
        larger ones pay less per-step overhead).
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
    pad_to: pad every batch to at least this many trajectories (padding lanes are never stepped),
        so that batches of different sizes reuse one compiled engine (sweeps pass their chunk size).
    share_params: where every trajectory has the same k_u, k_v, M, T and eps, pass them to the
        engine as scalars (default; fewer loads per step). False keeps one compiled path for every
        batch, so results do not depend on how a batch is split (rsjax sweep uses this).
    """

    method: str = "rk4"
    dtype: str = "float64"
    record_periods: int = 32
    store_every: int | None = None
    stiff_limit: float | None = None
    chunk: int = 100
    block: int = 512
    steps_per_period: int | None = None
    devices: int | None = None
    records: bool = True
    share_params: bool = True
    near_miss_margin: float = 1e-4
    pad_to: int | None = None

    def __post_init__(self):
        _checks.choice("method", self.method, METHODS)
        _checks.choice("dtype", self.dtype, DTYPES)
        _checks.integer("record_periods", self.record_periods, minimum=0)
        if self.store_every is not None:
            _checks.integer("store_every", self.store_every, minimum=0)
        for name in ("chunk", "block"):
            _checks.integer(name, getattr(self, name))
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
        _checks.number_in("near_miss_margin", self.near_miss_margin, 0.0, _engine.WINDOW)
        for name in ("records", "share_params"):
            _checks.boolean(name, getattr(self, name))
        if self.pad_to is not None:
            _checks.integer("pad_to", self.pad_to)


def resolve_reference(reference) -> Reference:
    if isinstance(reference, Reference):
        return reference
    if isinstance(reference, str) and reference in REFERENCES:
        return REFERENCES[reference]
    raise ValueError(f"reference: must be an rsjax.Reference or one of {', '.join(REFERENCES)}, "
                     f"got {reference!r}")


def batch_shape(x0: np.ndarray, p: Params, product: bool) -> tuple:
    pshape = np.broadcast_shapes(*(a.shape for a in p))
    try:
        return x0.shape[:-1] + pshape if product else np.broadcast_shapes(x0.shape[:-1], pshape)
    except ValueError:
        raise ValueError(f"initial_state: batch shape {x0.shape[:-1]} does not broadcast with the "
                         f"parameter shape {pshape} (use product=True for a cartesian product)") from None


AUTO_STORE = 16            # trajectories in a batch that keeps a coarse trajectory by default
AUTO_STORE_POINTS = 2000   # about how many states each keeps then

# tol's step doubling vouches for the step, so it may take RK4 closer to its stability edge
STIFF_LIMIT = {"dt": 1.0, "tol": 2.0}


def _stiff_limit(options: Options, tol) -> float:
    if options.stiff_limit is not None:
        return float(options.stiff_limit)
    return STIFF_LIMIT["dt" if tol is None else "tol"]


PIECE = 1 << 15   # lanes per device call: enough to fill the cores, small enough to show progress


def _run_pieces(cfg, flat_x, flat_p, n_p, tf, options, progress):
    """The engine over the batch in device calls of at most PIECE lanes, each padded to the same
    size (one compile). Lanes are independent, so this changes no result, provided every piece
    takes the same path: parameters are passed as scalars only where the whole batch shares them."""
    n = len(flat_x)
    if n <= PIECE:
        return _engine.run(cfg, flat_x, flat_p, n_p, tf, options.devices, options.pad_to)
    from tqdm import tqdm

    shared = cfg.shared and all(np.all(v == v[0]) for v in flat_p.values())
    cfg = dataclasses.replace(cfg, shared=bool(shared))
    lanes = max(PIECE, options.pad_to or 0)
    parts = []
    with tqdm(total=n, unit="traj", unit_scale=True, desc="simulate", disable=not progress,
              dynamic_ncols=True) as bar:
        for lo in range(0, n, PIECE):
            sl = slice(lo, min(lo + PIECE, n))
            parts.append(_engine.run(cfg, flat_x[sl], {k: v[sl] for k, v in flat_p.items()}, n_p, tf,
                                     options.devices, lanes))
            bar.update(sl.stop - sl.start)
    return {k: np.concatenate([p[k] for p in parts], axis=-1) for k in parts[0]}


def simulate(initial_state, params: Params | None = None, *, tf: float = 600.0,
             dt: float | None = None, tol: float | None = None,
             reference: Reference | str = PAPER, options: Options | None = None,
             product: bool = False, progress: bool = False) -> Solution:
    """Simulate the closed loop (1) + (16)-(17) from ``initial_state`` with ``params``.

    Returns a :class:`Solution` with, per trajectory, the hitting time of the eps-ball (located inside
    the step), a status (converged / not_converged / failed), the state where it stops, max |x^|,
    peak |u| and |v|, the control effort and |x^(kT)| at the first period boundaries.
    All validation happens here, before anything is compiled; bad input raises ValueError naming
    the parameter.

    The step: ``dt`` (default 0.01 s; each trajectory steps at T / n_p <= dt, n_p shared by the
    batch), or ``tol`` (seconds): each trajectory's step is chosen from tol and its own T, and
    checked by step doubling (rsjax._tolerance), so that its hitting time is within tol of the
    exact solution's or it is flagged ``near_miss``. ``config["dt"]`` then holds the largest step
    used, ``config["tol_halvings"]`` how many trajectories needed a finer one.

    A batch of more than PIECE trajectories runs as several device calls of PIECE lanes each (one
    compiled engine; the results are the same as in one call); ``progress`` shows a tqdm bar over
    them on stderr.
    """
    options = Options() if options is None else options
    if not isinstance(options, Options):
        raise ValueError(f"options: expected rsjax.Options, got {type(options).__name__}")
    x0 = _checks.initial_state(initial_state)
    p = _checks.params(params)
    ref = resolve_reference(reference)
    if tol is not None:
        if dt is not None:
            raise ValueError("dt: give dt or tol, not both")
        tol = _checks.positive_scalar("tol", tol)
        if options.store_every:   # None (the default) keeps none with tol
            raise ValueError("store_every: a stored trajectory needs one step for the batch; use dt, not tol")
        if options.steps_per_period is not None:
            raise ValueError("steps_per_period: fixes the step; use dt, not tol")
        tf = _checks.positive_scalar("tf", tf)
        most = _tolerance.steps_for_tol(tol, np.min(p.T), options.method) * 2 ** _tolerance.MAX_HALVINGS
        _checks.step_count(tf, float(np.min(p.T)) / most, name="tol")
    else:
        tf, dt = _checks.times(tf, 0.01 if dt is None else dt, p.T)
    shape = batch_shape(x0, p, product)
    if product:
        nx = len(x0.shape) - 1
        pb = [np.broadcast_to(a, np.broadcast_shapes(*(q.shape for q in p)))[(None,) * nx] for a in p]
        xb = x0.reshape(x0.shape[:-1] + (1,) * (len(shape) - nx) + (5,))
    else:
        pb, xb = list(p), x0
    flat_x = np.broadcast_to(xb, shape + (5,)).reshape(-1, 5)
    flat_p = {name: np.broadcast_to(a, shape).reshape(-1).astype(np.float64)
              for name, a in zip(Params._fields, pb)}
    n_p = None
    if tol is None:
        n_p = options.steps_per_period or steps_per_period(float(flat_p["T"].max()), dt)
        # the shortest T steps at T / n_p, which can be well below dt where the periods differ
        _checks.step_count(tf, float(flat_p["T"].min()) / n_p)
    store_every = options.store_every
    if store_every is None:   # a coarse trajectory for small batches, so that Solution.plot works
        small = n_p is not None and len(flat_x) <= AUTO_STORE
        store_every = math.ceil(tf * n_p / float(flat_p["T"].min()) / AUTO_STORE_POINTS) if small else 0
    n_store = 0
    if store_every:
        n_store = int(math.ceil(tf * n_p / float(flat_p["T"].min()) / store_every))
    # per lane: the carry and its copies (about 64 numbers), the recorded norms, the stored states;
    # the host holds the output once more, so count everything three times. The largest part is
    # what the error names.
    parts = {"initial_state": 64, "record_periods": options.record_periods, "store_every": 5 * n_store}
    _checks.memory(max(parts, key=parts.get), 3.0 * 8 * sum(parts.values()) * len(flat_x),
                   f"{len(flat_x)} trajectories with {options.record_periods} recorded periods and "
                   f"{n_store} stored states each")
    cfg = _engine.EngineConfig(method=options.method, reference=ref, record_periods=options.record_periods,
                               store_every=store_every, n_store=n_store, chunk=options.chunk,
                               block=options.block,
                               dtype=options.dtype, stiff_limit=_stiff_limit(options, tol),
                               records=options.records, shared=options.share_params)
    extra = {}
    if tol is None:
        raw = _run_pieces(cfg, flat_x, flat_p, n_p, tf, options, progress)
    else:
        raw, info = _tolerance.run(cfg, flat_x, flat_p, tf, tol, options.near_miss_margin,
                                   options.devices)
        dt, n_p = info["dt_max"], None
        extra = dict(tol=tol, dt_min=info["dt_min"], tol_halvings=int((info["halvings"] > 0).sum()),
                     tol_unverified=info["unverified"])
    config = dict(dataclasses.asdict(options), tf=tf, dt=dt, steps_per_period=n_p, store_every=store_every,
                  stiff_limit=cfg.stiff_limit,
                  reference=ref.name, product=product, ic_ndim=x0.ndim - 1, **extra)
    return Solution.from_engine(raw, flat_x, flat_p, shape, config, ref)
