"""The landscape Dataset from a complete chunk store: per-trajectory arrays on the (k_u, k_v, M, T, ic)
grid, per-point summaries with their uncertainty, the best point, and an atomic write."""

from __future__ import annotations

from typing import Any

import numpy as np

from .._margins import WINDOW
from .._params import Params
from .._status import Status
from ._config import GRID_KEYS
from ._store import READ_TRAJECTORIES, VARIABLES

PER_TRAJECTORY = (
    "hitting_time",
    "status",
    "peak_control",
    "effort",
    "near_miss",
    "entry_margin",
    "prior_margin",
)


def _summaries(ht, status, peak, near) -> dict:
    """The per-point summaries of (points, ic) arrays: each point from its own initial conditions
    alone, so a block of points gives the same bits as the whole grid."""
    conv = status == Status.CONVERGED
    worst = np.where(conv.all(axis=-1), np.where(conv, ht, -np.inf).max(axis=-1), np.inf)
    # the initial conditions that set hitting_time_max: those attaining it where every one
    # converged, else those that did not converge (they make it inf)
    attains = np.where(conv.all(axis=-1, keepdims=True), conv & (ht == worst[..., None]), ~conv)
    with np.errstate(invalid="ignore"):
        mean = np.where(conv.any(axis=-1), np.nansum(np.where(conv, ht, 0), -1) / conv.sum(-1), np.nan)
    unc = _uncertainty(ht, conv)
    return {
        "hitting_time_max": worst,
        "hitting_time_max_converged": unc["max_converged"],
        "hitting_time_max_exceedance": unc["exceedance"],
        "hitting_time_q90": unc["q"],
        "hitting_time_q90_low": unc["q_low"],
        "hitting_time_q90_high": unc["q_high"],
        "hitting_time_max_near_miss": (attains & near).any(axis=-1),
        "near_miss_count": near.sum(axis=-1).astype(np.int64),
        "hitting_time_mean": mean,
        "converged_fraction": conv.mean(axis=-1),
        "failed_fraction": (status == Status.FAILED).mean(axis=-1),
        "peak_control_max": peak.max(axis=-1),
    }


class _StoreVariable:
    """One per-trajectory variable of the store seen as its (k_u, k_v, M, T, ic) array, for
    dask.array.from_array: a block is a contiguous run of trajectories (see _block_chunks), read
    through the store's checksums."""

    def __init__(self, cstore, name, shape):
        self.cstore, self.name, self.shape = cstore, name, tuple(shape)
        self.dtype = np.dtype(VARIABLES[name][0])
        self.ndim = len(shape)

    def __getitem__(self, key):
        key = key if isinstance(key, tuple) else (key,)
        starts = [k.indices(n)[0] for k, n in zip(key, self.shape)]
        stops = [k.indices(n)[1] for k, n in zip(key, self.shape)]
        sub = tuple(b - a for a, b in zip(starts, stops))
        n = int(np.prod(sub))
        if n == 0:
            return np.empty(sub, self.dtype)
        # contiguous in C order: single steps, then one partial axis, then whole axes
        k = next((ax for ax in range(len(sub)) if sub[ax] > 1), len(sub) - 1)
        if any(sub[ax] != self.shape[ax] for ax in range(k + 1, len(sub))) or any(
            k_.step not in (None, 1) for k_ in key
        ):
            raise ValueError(f"{self.name}: a block of the store must be a contiguous run of trajectories")
        lo = int(np.ravel_multi_index(starts, self.shape))
        return self.cstore.read(lo, lo + n, names=(self.name,))[self.name].reshape(sub)

    def __getstate__(self):
        # to a worker process: the store by its path (a store in memory goes as it is)
        if self.cstore.path is None:
            return self.__dict__
        return dict(self.__dict__, cstore=(self.cstore.path, self.cstore.store_id))

    def __setstate__(self, state):
        from ._store import ChunkStore

        if isinstance(state["cstore"], tuple):
            state = dict(state, cstore=ChunkStore.attach(*state["cstore"]))
        self.__dict__.update(state)


def _block_chunks(shape, target: int):
    """Dask chunks of ``shape`` whose every block is a contiguous run of at most about ``target``
    flat elements (C order): whole trailing axes, the first axis that does not fit split, and
    single steps along the axes before it."""
    inner, tail = 1, ()
    for ax in range(len(shape) - 1, -1, -1):
        n = shape[ax]
        if inner * n <= target:
            tail, inner = ((n,),) + tail, inner * n
            continue
        m = max(1, target // inner)
        split = (m,) * (n // m) + ((n % m,) if n % m else ())
        return tuple((1,) * shape[a] for a in range(ax)) + (split,) + tail
    return tail


def _floquet_rates(axes, grid_shape):
    """The spectral radius and e-folding time at every grid point, FLOQUET_BLOCK points at a time:
    floquet() holds a fine step grid of its own for every point of a call, so a whole large grid at
    once would not fit (a grid of at most FLOQUET_BLOCK points is one call, as it always was)."""
    from .._floquet import floquet
    from ._plan import FLOQUET_BLOCK

    n = int(np.prod(grid_shape))
    rho, efold = np.empty(n), np.empty(n)
    for a in range(0, n, FLOQUET_BLOCK):
        b = min(n, a + FLOQUET_BLOCK)
        idx = np.unravel_index(np.arange(a, b), grid_shape)
        f = floquet(Params(*(ax[i] for ax, i in zip(axes, idx)), eps=1.0), strict=False)
        rho[a:b], efold[a:b] = f.spectral_radius, f.efold_time
    return rho.reshape(grid_shape), efold.reshape(grid_shape)


def _read(cstore, shape: tuple, lazy: bool):
    """The complete store read in blocks of whole grid points, each block summarised on its own:
    returns (the per-point summaries, flat; the per-trajectory arrays in ``shape``: held whole, or
    with ``lazy`` Dask arrays that read the store when computed)."""
    n_ic = shape[-1]
    n_points = int(np.prod(shape[:-1]))
    n_total = n_points * n_ic
    per_block = max(1, -(-max(READ_TRAJECTORIES, cstore.chunk_size) // n_ic))
    summ, held = None, None
    if not lazy:
        held = {name: np.empty(n_total, VARIABLES[name][0]) for name in PER_TRAJECTORY}
    for p0 in range(0, n_points, per_block):
        p1 = min(n_points, p0 + per_block)
        flat = cstore.read(p0 * n_ic, p1 * n_ic)
        blk = {k: v.reshape(p1 - p0, n_ic) for k, v in flat.items()}
        s = _summaries(blk["hitting_time"], blk["status"], blk["peak_control"], blk["near_miss"])
        if summ is None:
            summ = {k: np.empty(n_points, v.dtype) for k, v in s.items()}
        for k, v in s.items():
            summ[k][p0:p1] = v
        if held is not None:
            for k in PER_TRAJECTORY:
                held[k][p0 * n_ic : p1 * n_ic] = flat[k]
    if lazy:
        import dask.array as da

        chunks: Any = _block_chunks(shape, per_block * n_ic)  # (Dask's from_array is not annotated)
        trajectory = {
            name: da.from_array(
                _StoreVariable(cstore, name, shape),
                chunks=chunks,
                lock=False,
                asarray=True,
                fancy=False,
                meta=np.empty((0,) * len(shape), VARIABLES[name][0]),
                name=f"rsjax-store-{name}-{cstore.store_id}",
            )
            for name in PER_TRAJECTORY
        }
    else:
        assert held is not None
        trajectory = {name: held[name].reshape(shape) for name in PER_TRAJECTORY}
    assert summ is not None  # a store has at least one grid point
    return summ, trajectory


def _near_miss_notes(ds, delta: float, tol: bool) -> None:
    """The notes on the near-miss flags and the margins behind them, in place."""
    ds["near_miss_count"].attrs["note"] = "initial conditions flagged near_miss, per grid point"
    ds["near_miss"].attrs["note"] = (
        f"ill-conditioned hitting time: entry_margin or prior_margin below {delta:g} "
        "(run.near_miss_margin); a relative change of that size in eps, the state or the step can "
        "move the hitting time by about T/2"
        + ("; with tol also where the certificate's second run could not vouch for it" if tol else "")
    )
    ds["entry_margin"].attrs["note"] = "1 - min|x^|/eps over the dip that entered; NaN unless converged"
    ds["prior_margin"].attrs["note"] = (
        "min |x^|/eps - 1 over the earlier approaches measured (every "
        f"one within {WINDOW:.1%} of eps is); inf where none was"
    )


def _describe(ds, cfg, cstore, n_ic: int, n_p) -> None:
    """The landscape's notes on its variables and its attributes (CF, the config, the store's key,
    the step), in place."""
    from .._cf import annotate
    from .._version import __version__

    delta = cfg["run"]["near_miss_margin"]
    ds["hitting_time_max"].attrs["note"] = (
        "inf where some initial condition did not converge within tf; "
        "hitting_time_max_near_miss says whether it is fragile"
    )
    ds["hitting_time_max_near_miss"].attrs["note"] = (
        "whether an initial condition that sets hitting_time_max is a near miss (near_miss): one "
        "attaining the maximum where all converged, else one that did not converge"
    )
    measure = (
        "the initial conditions of the file, taken as iid draws from some measure"
        if cfg["initial_conditions"]["kind"] == "file"
        else f"uniform {'on the sphere' if cfg['initial_conditions']['kind'] == 'sphere' else 'in the ball'}"
        f" of radius {cfg['initial_conditions']['radius']:g}"
    )
    ds["hitting_time_max_converged"].attrs["note"] = (
        "the largest hitting time over the converged initial conditions only; NaN where none converged"
    )
    ds["hitting_time_max_exceedance"].attrs["note"] = (
        f"with confidence {CONFIDENCE:g}, the share of the initial-condition measure ({measure}) whose "
        f"hitting time exceeds hitting_time_max_converged is below this: 1 - {1 - CONFIDENCE:g}^(1/{n_ic}) "
        "where every initial condition converged, else the one-sided Clopper-Pearson bound with the "
        "not-converged ones above it (scipy.stats.binomtest); the maximum itself is a lower bound "
        "of the worst case and has no interval"
    )
    for k in ("q90", "q90_low", "q90_high"):
        ds[f"hitting_time_{k}"].attrs["note"] = (
            f"the {QUANTILE:g}-quantile of the hitting time over the initial conditions and its "
            f"{CONFIDENCE:.0%} order-statistic (binomial, distribution-free) interval; inf where it "
            "falls on an initial condition that did not converge within tf, low 0 and high inf where "
            f"{n_ic} initial conditions cannot bound it"
        )
    ds.attrs.update(measure=measure, quantile=QUANTILE, confidence=CONFIDENCE)
    _near_miss_notes(ds, delta, bool(cfg["run"].get("tol")))
    annotate(
        ds,
        title="rsjax sweep: a landscape of the regulator's hitting times over (k_u, k_v, M, T)",
        config=cfg.to_dict(),
    )
    ds.attrs.update(
        rsjax_version=__version__,
        seed=int(cfg["initial_conditions"]["seed"]),
        near_miss_margin=float(delta),
        config_hash=cstore.config_hash,
        chunk_size=cstore.chunk_size,
        n_chunks=cstore.n_chunks,
    )
    if n_p is None:
        ds.attrs["tol"] = float(cfg["run"]["tol"])
    else:
        ds.attrs["steps_per_period"] = int(n_p)


def build_dataset(cfg, cstore, x0, shape, axes, n_p):
    """The landscape from a complete chunk store, every chunk read through its checksums (a damaged
    one raises StoreDamaged naming it): per-trajectory arrays on (k_u, k_v, M, T, ic), the per-point
    summaries and (optionally) the Floquet rates.

    The store is read in blocks of whole grid points, each summarised on its own. What is held: the
    summaries (a dozen numbers per grid point), one block, and the per-trajectory arrays
    themselves (42 bytes a trajectory) where they are at most _plan.EAGER_BYTES or Dask is not
    installed; above that they are Dask arrays that read the store (through its checksums) when
    they are computed or written, so the output streams to disk block by block."""
    import xarray as xr

    from ._plan import EAGER_BYTES, TRAJECTORY_BYTES, _have_dask

    n_ic = shape[-1]
    grid_shape = tuple(shape[:-1])
    n_points = int(np.prod(grid_shape))
    n_total = n_points * n_ic
    lazy = TRAJECTORY_BYTES * n_total > EAGER_BYTES and _have_dask()
    summ, trajectory = _read(cstore, shape, lazy)
    dims = GRID_KEYS + ("ic",)
    ds = xr.Dataset(
        {
            **{name: (dims, trajectory[name]) for name in PER_TRAJECTORY},
            **{k: (GRID_KEYS, v.reshape(grid_shape)) for k, v in summ.items()},
            "initial_state": (("ic", "state"), x0),
        },
        coords={
            **{k: axes[i] for i, k in enumerate(GRID_KEYS)},
            "ic": np.arange(len(x0)),
            "state": ["x", "y", "z1", "z2", "z3"],
        },
    )
    if cfg["run"].get("floquet", True):
        rho, efold = _floquet_rates(axes, grid_shape)
        ds["spectral_radius"] = (GRID_KEYS, rho)
        ds["efold_time"] = (GRID_KEYS, efold)
    _describe(ds, cfg, cstore, len(x0), n_p)
    return ds


QUANTILE = 0.9  # the high quantile that carries each grid point's uncertainty
CONFIDENCE = 0.95


def _uncertainty(ht: np.ndarray, conv: np.ndarray) -> dict:
    """Per grid point (all but the last, ic, axis): the max over the converged, its exceedance
    bound, and the QUANTILE-quantile with its order-statistic interval (rsjax._stats); a lane that
    did not converge is censored at tf (tau = inf)."""
    from .._stats import exceedance_bound, order_statistic_ranks

    n = ht.shape[-1]
    tau = np.sort(np.where(conv, ht, np.inf), axis=-1)
    max_conv = np.where(conv.any(axis=-1), np.where(conv, ht, -np.inf).max(axis=-1), np.nan)
    above = (~conv).sum(axis=-1)
    table = np.array([exceedance_bound(k, n, CONFIDENCE) for k in range(n + 1)])
    exceed = np.where(conv.any(axis=-1), table[above], np.nan)
    lo, hi = order_statistic_ranks(n, QUANTILE, CONFIDENCE)
    q = tau[..., min(n - 1, max(0, int(np.ceil(QUANTILE * n)) - 1))]
    q_low = tau[..., lo] if lo is not None else np.zeros(tau.shape[:-1])
    q_high = tau[..., hi] if hi is not None else np.full(tau.shape[:-1], np.inf)
    return {"max_converged": max_conv, "exceedance": exceed, "q": q, "q_low": q_low, "q_high": q_high}


def best_point(ds, peak_control_bound: float | None = None) -> dict:
    """Where the worst-case hitting time is smallest, optionally with peak control <= bound;
    ``near_miss`` says whether that worst case is a near miss (hitting_time_max_near_miss)."""
    worst = ds["hitting_time_max"].values.copy()
    if peak_control_bound is not None:
        worst[ds["peak_control_max"].values > peak_control_bound] = np.inf
    if not np.isfinite(worst).any():
        return {"found": False, "peak_control_bound": peak_control_bound}
    idx = np.unravel_index(np.argmin(worst), worst.shape)
    point = {k: float(ds[k].values[i]) for k, i in zip(GRID_KEYS, idx)}
    out = {
        "found": True,
        "params": point,
        "hitting_time_max": float(worst[idx]),
        "peak_control_max": float(ds["peak_control_max"].values[idx]),
        "peak_control_bound": peak_control_bound,
    }
    if "hitting_time_max_near_miss" in ds:  # sweeps written before rsjax had near misses lack it
        out["near_miss"] = bool(ds["hitting_time_max_near_miss"].values[idx])
    if "hitting_time_q90" in ds:  # nor the uncertainty, before issue 13

        def interval(i):  # [low, high]; None for an end no order statistic gives (JSON has no inf)
            v = [float(ds[f"hitting_time_q90_{e}"].values[i]) for e in ("low", "high")]
            return [x if np.isfinite(x) else None for x in v]

        out["exceedance"] = float(ds["hitting_time_max_exceedance"].values[idx])
        out["q90"] = float(ds["hitting_time_q90"].values[idx])
        out["q90_interval"] = interval(idx)
        order = np.argsort(worst, axis=None, kind="stable")
        ru = np.unravel_index(order[1], worst.shape) if worst.size > 1 else None
        if ru is None or not np.isfinite(worst[ru]):
            out["runner_up"] = None
            out["overlaps_runner_up"] = None
        else:
            a, b = out["q90_interval"], interval(ru)
            out["runner_up"] = {
                "params": {k: float(ds[k].values[i]) for k, i in zip(GRID_KEYS, ru)},
                "hitting_time_max": float(worst[ru]),
                "q90": float(ds["hitting_time_q90"].values[ru]),
                "q90_interval": b,
            }
            # overlapping intervals: the sample cannot tell the best point from the runner-up
            lo_a, lo_b = (-np.inf if x[0] is None else x[0] for x in (a, b))
            hi_a, hi_b = (np.inf if x[1] is None else x[1] for x in (a, b))
            out["overlaps_runner_up"] = bool(lo_a <= hi_b and lo_b <= hi_a)
    return out
