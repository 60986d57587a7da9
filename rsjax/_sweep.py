"""Landscapes: grids of (k_u, k_v, M, T) evaluated on one seeded set of initial conditions, written
as an xarray Dataset (netCDF, or Zarr when installed) with per-point summaries and the config.

TOML schema (unknown keys are refused, naming the key):

    [grid]                 # each of k_u, k_v, M, T: a number, a list, or {start, stop, num, log = false}
    [initial_conditions]   # kind = "sphere" | "ball" | "file", radius, count, seed, path
    [run]                  # eps, tf, dt or tol, dtype, floquet (bool), peak_control_bound, chunk_size,
                           # near_miss_margin (all optional)
    [output]               # path, ending .nc or .zarr

``tol`` (seconds) replaces dt: each trajectory's step is chosen from tol and its own T and checked
by step doubling (simulate(tol=)); giving both is refused.

The flattened grid x initial conditions runs in chunks (rsjax/_executors.py); each finished chunk
goes to a resumable Zarr chunk store beside the output (rsjax/_store.py), and the Dataset is built
from the store once every chunk is done.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
import tomllib
import warnings

import numpy as np

from ._ics import load_ics
from ._params import (
    PAPER_VALUES,
    Params,
    check_positive,
    positive_scalar,
    steps_per_period,
    validate_time,
)
from ._settle import sample_ics

GRID_KEYS = ("k_u", "k_v", "M", "T")
SCHEMA = {
    "grid": {"k_u", "k_v", "M", "T"},
    "initial_conditions": {"kind", "radius", "count", "seed", "path"},
    "run": {"eps", "tf", "dt", "tol", "dtype", "floquet", "peak_control_bound", "chunk_size",
            "near_miss_margin"},
    "output": {"path"},
}


def _grid_values(name, spec) -> np.ndarray:
    if isinstance(spec, dict):
        extra = set(spec) - {"start", "stop", "num", "log"}
        if extra:
            raise ValueError(f"grid.{name}.{min(extra)}: unknown key (use start, stop, num, log)")
        for k in ("start", "stop", "num"):
            if k not in spec:
                raise ValueError(f"grid.{name}.{k}: missing")
        num = spec["num"]
        if not isinstance(num, int) or num < 1:
            raise ValueError(f"grid.{name}.num: must be a positive integer, got {num!r}")
        lo = check_positive(f"grid.{name}.start", spec["start"]).item()
        hi = check_positive(f"grid.{name}.stop", spec["stop"]).item()
        vals = np.geomspace(lo, hi, num) if spec.get("log", False) else np.linspace(lo, hi, num)
    else:
        vals = np.atleast_1d(np.asarray(spec, dtype=float)) if not isinstance(spec, list) or spec else np.array([])
    if vals.size == 0:
        raise ValueError(f"grid.{name}: is empty")
    return check_positive(f"grid.{name}", vals)


def load_config(path: str) -> dict:
    """Read and validate a sweep TOML file into a normalised config dict."""
    try:
        with open(path, "rb") as f:
            raw = tomllib.load(f)
    except OSError as e:
        raise ValueError(f"config: cannot read {path!r}: {e.strerror}") from None
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"config: {path!r} is not valid TOML: {e}") from None
    return normalise(raw, base=os.path.dirname(os.path.abspath(path)))


def normalise(raw: dict, base: str = ".") -> dict:
    for section, table in raw.items():
        if section not in SCHEMA:
            raise ValueError(f"{section}: unknown section (expected {', '.join(SCHEMA)})")
        if not isinstance(table, dict):
            raise ValueError(f"{section}: must be a table")  # noqa: TRY004 (bad input is a ValueError here)
        for key in table:
            if key not in SCHEMA[section]:
                raise ValueError(f"{section}.{key}: unknown key")
    g = raw.get("grid", {})
    grid = {k: _grid_values(k, g.get(k, PAPER_VALUES[k])).tolist() for k in GRID_KEYS}
    ic = {"kind": "sphere", "radius": 1.0, "count": 64, "seed": 0}
    ic.update(raw.get("initial_conditions", {}))
    if ic["kind"] not in ("sphere", "ball", "file"):
        raise ValueError(f"initial_conditions.kind: must be sphere, ball or file, got {ic['kind']!r}")
    if ic["kind"] == "file":
        if "path" not in ic:
            raise ValueError("initial_conditions.path: required when kind = \"file\"")
        ic["path"] = os.path.join(base, ic["path"])
    else:
        ic["radius"] = float(check_positive("initial_conditions.radius", ic["radius"]))
        if not isinstance(ic["count"], int) or ic["count"] < 1:
            raise ValueError(f"initial_conditions.count: must be a positive integer, got {ic['count']!r}")
    if not isinstance(ic["seed"], int):
        raise ValueError(f"initial_conditions.seed: must be an integer, got {ic['seed']!r}")  # noqa: TRY004
    given = raw.get("run", {})
    run = {"eps": PAPER_VALUES["eps"], "tf": 600.0, "dt": 0.01, "dtype": "float64", "floquet": True,
           "near_miss_margin": NEAR_MISS_MARGIN}
    run.update(given)
    for k in ("eps", "tf") + (("tol",) if "tol" in given else ("dt",)):
        if isinstance(run[k], (bool, str)):
            raise ValueError(f"run.{k}: must be a positive number, got {run[k]!r}")
        run[k] = positive_scalar(f"run.{k}", run[k])
    if "tol" in given:
        if "dt" in given:
            raise ValueError("run.tol: give run.dt or run.tol, not both (tol chooses the step)")
        run["dt"] = None
    m = run["near_miss_margin"]
    from ._engine import WINDOW

    if isinstance(m, bool) or not isinstance(m, (int, float)) or not 0 <= m < WINDOW:
        raise ValueError(f"run.near_miss_margin: must be a number in [0, {WINDOW}), got {m!r}")
    run["near_miss_margin"] = float(m)
    if "peak_control_bound" in run:
        run["peak_control_bound"] = float(check_positive("run.peak_control_bound", run["peak_control_bound"]))
    if "chunk_size" in run:
        _check_chunk_size(run["chunk_size"], "run.chunk_size")
    if run["dtype"] not in ("float64", "float32"):
        raise ValueError(f"run.dtype: must be float64 or float32, got {run['dtype']!r}")
    out = raw.get("output", {}).get("path", "out/sweep.nc")
    if not out.endswith((".nc", ".zarr")):
        raise ValueError(f"output.path: must end in .nc or .zarr, got {out!r}")
    return {"grid": grid, "initial_conditions": ic, "run": run, "output": {"path": out}}


def initial_conditions(ic: dict) -> np.ndarray:
    if ic["kind"] == "file":
        return load_ics(ic["path"], "initial_conditions.path")
    return sample_ics(ic["count"], ic["radius"], ic["seed"], ic["kind"])


DEFAULT_CHUNK_SIZE = 4096
NEAR_MISS_MARGIN = 1e-4     # Options.near_miss_margin's default


def sweep_shape(cfg: dict, x0: np.ndarray) -> tuple:
    """(len k_u, len k_v, len M, len T, number of initial conditions)."""
    return tuple(len(cfg["grid"][k]) for k in GRID_KEYS) + (len(x0),)


def config_hash(cfg: dict, x0: np.ndarray, n_p: int | None) -> str:
    """What the stored numbers depend on, hashed: the grid, the initial conditions themselves (not the
    file they came from), the run settings (eps, tf, dt or tol, dtype, near_miss_margin) and the
    engine's shared steps per period (None with tol). The chunk size, the output path,
    peak_control_bound and floquet are left out: they change no stored number."""
    r = cfg["run"]
    run = {k: r[k] for k in ("eps", "tf", "dt", "dtype")}
    run.update(tol=r.get("tol"), near_miss_margin=r.get("near_miss_margin", NEAR_MISS_MARGIN))
    doc = json.dumps({"grid": cfg["grid"], "run": run,
                      "steps_per_period": None if n_p is None else int(n_p), "method": "rk4",
                      "x0_sha256": hashlib.sha256(np.ascontiguousarray(x0, "<f8").tobytes()).hexdigest()},
                     sort_keys=True)
    return hashlib.sha256(doc.encode()).hexdigest()


def _check_chunk_size(chunk_size, name="chunk_size"):
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, (int, np.integer)) or chunk_size < 1:
        raise ValueError(f"{name}: must be a positive integer, got {chunk_size!r}")
    return int(chunk_size)


def run_sweep(cfg: dict, *, output: str | None = None, store: str | None = None,
              chunk_size: int | None = None, executor: str = "local", scheduler: str | None = None,
              workers: int | None = None, overwrite: bool = False, progress: bool = False,
              retries: int = 3, log=None):
    """Evaluate the grid in chunks of ``chunk_size`` trajectories; returns the xarray Dataset.

    output: write the Dataset there at the end (.nc or .zarr); checked for writability first.
    store: the resumable chunk store (Zarr); default beside ``output`` (``NAME.chunks.zarr``), or in
        memory when neither is given. Chunks already done there are skipped; a store made by a
        different config is refused unless ``overwrite``.
    executor: "local" (this process, sharded over its JAX devices) or "dask" (``scheduler``: a Dask
        scheduler address; else a LocalCluster of ``workers`` spawned processes).
    progress: a tqdm bar over the chunks; log: a callable taking one-line notes (resume, chunking).
    The result is bit-for-bit the same whatever the chunk size, the executor, or how often the run
    was interrupted and resumed.
    """
    from ._executors import EXECUTORS, ChunkPlan, run_dask, run_local
    from ._store import ChunkStore, check_writable, default_store_path

    log = log or (lambda msg: None)
    if executor not in EXECUTORS:
        raise ValueError(f"executor: must be one of {', '.join(EXECUTORS)}, got {executor!r}")
    if executor == "local" and (scheduler is not None or workers is not None):
        raise ValueError(f"{'scheduler' if scheduler is not None else 'workers'}: only for executor 'dask'")
    if scheduler is not None and workers is not None:
        raise ValueError("workers: sets the size of a local Dask cluster; not with a scheduler address")
    if workers is not None:
        _check_chunk_size(workers, "workers")
    if executor == "dask":
        from ._executors import _import_distributed

        _import_distributed()
    requested = chunk_size if chunk_size is not None else cfg["run"].get("chunk_size", DEFAULT_CHUNK_SIZE)
    requested = _check_chunk_size(requested)
    if output is not None:
        if not output.endswith((".nc", ".zarr")):
            raise ValueError(f"output.path: must end in .nc or .zarr, got {output!r}")
        check_writable(output, "output.path")
        store = store or default_store_path(output)
    if store is not None:
        check_writable(store, "store")
    elif executor == "dask":
        raise ValueError("store: the dask executor needs a store path (or an output) every worker can reach")

    t0 = time.perf_counter()
    if executor == "local":
        import jax

        if len(jax.devices()) == 1:
            log("note: one JAX device: the engine compiles differently on one device, so the last "
                "bits differ from runs on two or more (rsjax.use_all_cores(2) before any JAX work)")
    x0 = initial_conditions(cfg["initial_conditions"])
    shape = sweep_shape(cfg, x0)
    n_total = int(np.prod(shape))
    run = cfg["run"]
    axes = tuple(np.asarray(cfg["grid"][k], dtype=np.float64) for k in GRID_KEYS)
    tol = run.get("tol")
    if tol is None:
        validate_time(run["tf"], run["dt"], axes[3])
        # dt: the steps per period are shared by a batch, so they are fixed from the whole grid
        n_p = steps_per_period(float(axes[3].max()), run["dt"])
    else:
        n_p = None     # tol: each trajectory's step follows from tol and its own T
    h = config_hash(cfg, x0, n_p)
    cs = min(requested, n_total)
    cstore = ChunkStore.open(store, config_hash=h, n_total=n_total, chunk_size=cs, overwrite=overwrite,
                             attrs={"config": json.dumps(cfg), "shape": list(shape),
                                    "steps_per_period": None if n_p is None else int(n_p)})
    if cstore.chunk_size != cs:
        log(f"store: resuming {store} with its chunk size {cstore.chunk_size} (not {cs})")
    plan = ChunkPlan(x0=x0, axes=axes, eps=run["eps"], tf=run["tf"], dt=run["dt"], dtype=run["dtype"],
                     steps_per_period=n_p, chunk_size=cstore.chunk_size, n_total=n_total, tol=tol,
                     near_miss_margin=run.get("near_miss_margin", NEAR_MISS_MARGIN))
    done = cstore.done()
    pending = [int(i) for i in np.flatnonzero(~done)]
    if done.all():
        log(f"store: all {cstore.n_chunks} chunks already done in {store}; nothing to compute")
    elif done.any():
        log(f"store: {int(done.sum())} of {cstore.n_chunks} chunks already done in {store}; resuming")
    sizes = {i: -np.subtract(*plan.bounds(i)) for i in pending}
    bar = _progress_bar(n_total, n_total - sum(sizes.values()), cstore.n_chunks, int(done.sum()), progress)

    def on_done(i):
        bar.chunks_done += 1
        bar.set_postfix_str(f"{bar.chunks_done}/{cstore.n_chunks} chunks", refresh=False)
        bar.update(int(sizes[i]))

    try:
        if executor == "dask":
            run_dask(plan, cstore, pending, on_done, scheduler=scheduler, workers=workers, retries=retries)
        else:
            run_local(plan, cstore, pending, on_done)
    finally:
        bar.close()
    ds = _dataset(cfg, cstore, x0, shape, axes, n_p)
    ds.attrs["elapsed_s"] = time.perf_counter() - t0
    if output is not None:
        try:
            write(ds, output)
        except OSError as e:
            raise OSError(e.errno, f"output.path: writing {output!r} failed ({e.strerror or e}); all "
                                   f"{cstore.n_chunks} chunks are complete in {store}, and a rerun "
                                   f"writes the output from them") from e
    return ds


def _progress_bar(total, initial, n_chunks, chunks_done, enabled):
    from tqdm import tqdm

    # the bar counts trajectories, so its rate is trajectories per second and its ETA follows the
    # work left, whatever the chunk size; the chunks done are its postfix
    bar = tqdm(total=total, initial=initial, unit="traj", unit_scale=total >= 100_000, desc="sweep",
               disable=not enabled, dynamic_ncols=True, smoothing=0.1)
    bar.chunks_done = chunks_done
    bar.set_postfix_str(f"{chunks_done}/{n_chunks} chunks", refresh=False)
    return bar


def _dataset(cfg, cstore, x0, shape, axes, n_p):
    """The landscape from a complete chunk store: per-trajectory arrays reshaped to
    (k_u, k_v, M, T, ic), then the per-point summaries and (optionally) the Floquet rates."""
    import xarray as xr

    from . import __version__

    flat = cstore.read()
    ht, status, peak, effort, near, entry, prior = (
        flat[k].reshape(shape) for k in ("hitting_time", "status", "peak_control", "effort", "near_miss",
                                         "entry_margin", "prior_margin"))
    conv = status == 1
    dims = GRID_KEYS + ("ic",)
    worst = np.where(conv.all(axis=-1), np.where(conv, ht, -np.inf).max(axis=-1), np.inf)
    # the initial conditions that set hitting_time_max: those attaining it where every one
    # converged, else those that did not converge (they make it inf)
    attains = np.where(conv.all(axis=-1, keepdims=True), conv & (ht == worst[..., None]), ~conv)
    with np.errstate(invalid="ignore"):
        mean = np.where(conv.any(axis=-1), np.nansum(np.where(conv, ht, 0), -1) / conv.sum(-1), np.nan)
    unc = _uncertainty(ht, conv)
    ds = xr.Dataset(
        {
            "hitting_time": (dims, ht),
            "status": (dims, status),
            "peak_control": (dims, peak),
            "effort": (dims, effort),
            "near_miss": (dims, near),
            "entry_margin": (dims, entry),
            "prior_margin": (dims, prior),
            "hitting_time_max": (GRID_KEYS, worst),
            "hitting_time_max_converged": (GRID_KEYS, unc["max_converged"]),
            "hitting_time_max_exceedance": (GRID_KEYS, unc["exceedance"]),
            "hitting_time_q90": (GRID_KEYS, unc["q"]),
            "hitting_time_q90_low": (GRID_KEYS, unc["q_low"]),
            "hitting_time_q90_high": (GRID_KEYS, unc["q_high"]),
            "hitting_time_max_near_miss": (GRID_KEYS, (attains & near).any(axis=-1)),
            "near_miss_count": (GRID_KEYS, near.sum(axis=-1).astype(np.int64)),
            "hitting_time_mean": (GRID_KEYS, mean),
            "converged_fraction": (GRID_KEYS, conv.mean(axis=-1)),
            "failed_fraction": (GRID_KEYS, (status == 2).mean(axis=-1)),
            "peak_control_max": (GRID_KEYS, peak.max(axis=-1)),
            "initial_state": (("ic", "state"), x0),
        },
        coords={**{k: axes[i] for i, k in enumerate(GRID_KEYS)}, "ic": np.arange(len(x0)),
                "state": ["x", "y", "z1", "z2", "z3"]},
    )
    if cfg["run"].get("floquet", True):
        from ._floquet import floquet

        mesh = np.meshgrid(*axes, indexing="ij")
        f = floquet(Params(*mesh, eps=1.0), strict=False)
        ds["spectral_radius"] = (GRID_KEYS, f.spectral_radius)
        ds["efold_time"] = (GRID_KEYS, f.efold_time)
    delta = cfg["run"].get("near_miss_margin", NEAR_MISS_MARGIN)
    ds["hitting_time_max"].attrs["note"] = ("inf where some initial condition did not converge within tf; "
                                            "hitting_time_max_near_miss says whether it is fragile")
    ds["hitting_time_max_near_miss"].attrs["note"] = (
        "whether an initial condition that sets hitting_time_max is a near miss (near_miss): one "
        "attaining the maximum where all converged, else one that did not converge")
    n_ic = len(x0)
    measure = ("the initial conditions of the file, taken as iid draws from some measure"
               if cfg["initial_conditions"]["kind"] == "file" else
               f"uniform {'on the sphere' if cfg['initial_conditions']['kind'] == 'sphere' else 'in the ball'}"
               f" of radius {cfg['initial_conditions']['radius']:g}")
    ds["hitting_time_max_converged"].attrs["note"] = (
        "the largest hitting time over the converged initial conditions only; NaN where none converged")
    ds["hitting_time_max_exceedance"].attrs["note"] = (
        f"with confidence {CONFIDENCE:g}, the share of the initial-condition measure ({measure}) whose "
        f"hitting time exceeds hitting_time_max_converged is below this: 1 - {1 - CONFIDENCE:g}^(1/{n_ic}) "
        "where every initial condition converged, else the one-sided Clopper-Pearson bound with the "
        "not-converged ones above it (scipy.stats.binomtest); the maximum itself is a lower bound "
        "of the worst case and has no interval")
    for k in ("q90", "q90_low", "q90_high"):
        ds[f"hitting_time_{k}"].attrs["note"] = (
            f"the {QUANTILE:g}-quantile of the hitting time over the initial conditions and its "
            f"{CONFIDENCE:.0%} order-statistic (binomial, distribution-free) interval; inf where it "
            "falls on an initial condition that did not converge within tf, low 0 and high inf where "
            f"{n_ic} initial conditions cannot bound it")
    ds.attrs.update(measure=measure, quantile=QUANTILE, confidence=CONFIDENCE)
    ds["near_miss_count"].attrs["note"] = "initial conditions flagged near_miss, per grid point"
    ds["near_miss"].attrs["note"] = (
        f"ill-conditioned hitting time: entry_margin or prior_margin below {delta:g} "
        "(run.near_miss_margin); a relative change of that size in eps, the state or the step can "
        "move the hitting time by about T/2" + ("; with tol also where step doubling could not "
                                                 "vouch for it" if cfg["run"].get("tol") else ""))
    ds["entry_margin"].attrs["note"] = "1 - min|x^|/eps over the dip that entered; NaN unless converged"
    ds["prior_margin"].attrs["note"] = ("min |x^|/eps - 1 over the earlier approaches measured (every "
                                        "one within 2.5% of eps is); inf where none was")
    ds["status"].attrs["codes"] = "1 converged, 2 failed, 3 not_converged"
    ds.attrs.update(config=json.dumps(cfg), rsjax_version=__version__,
                    seed=int(cfg["initial_conditions"]["seed"]), near_miss_margin=float(delta),
                    config_hash=cstore.config_hash, chunk_size=cstore.chunk_size,
                    n_chunks=cstore.n_chunks)
    if n_p is None:
        ds.attrs["tol"] = float(cfg["run"]["tol"])
    else:
        ds.attrs["steps_per_period"] = int(n_p)
    return ds


QUANTILE = 0.9        # the high quantile that carries each grid point's uncertainty
CONFIDENCE = 0.95


def _uncertainty(ht: np.ndarray, conv: np.ndarray) -> dict:
    """Per grid point (all but the last, ic, axis): the max over the converged, its exceedance
    bound, and the QUANTILE-quantile with its order-statistic interval (rsjax._stats); a lane that
    did not converge is censored at tf (tau = inf)."""
    from ._stats import exceedance_bound, order_statistic_ranks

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
    out = {"found": True, "params": point, "hitting_time_max": float(worst[idx]),
           "peak_control_max": float(ds["peak_control_max"].values[idx]),
           "peak_control_bound": peak_control_bound}
    if "hitting_time_max_near_miss" in ds:   # sweeps written before rsjax had near misses lack it
        out["near_miss"] = bool(ds["hitting_time_max_near_miss"].values[idx])
    if "hitting_time_q90" in ds:             # nor the uncertainty, before issue 13
        def interval(i):   # [low, high]; None for an end no order statistic gives (JSON has no inf)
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
            out["runner_up"] = {"params": {k: float(ds[k].values[i]) for k, i in zip(GRID_KEYS, ru)},
                                "hitting_time_max": float(worst[ru]), "q90": float(ds["hitting_time_q90"].values[ru]),
                                "q90_interval": b}
            # overlapping intervals: the sample cannot tell the best point from the runner-up
            hi_a, hi_b = (np.inf if x[1] is None else x[1] for x in (a, b))
            out["overlaps_runner_up"] = bool(a[0] <= hi_b and b[0] <= hi_a)
    return out


def write(ds, path: str) -> str:
    """Write ``ds`` to ``path`` (.zarr or netCDF) under a temporary name, then rename it into place:
    a kill mid-write never leaves a torn file where the output should be."""
    parent = os.path.dirname(os.path.abspath(path))
    os.makedirs(parent, exist_ok=True)
    tmp = os.path.join(parent, f".{os.path.basename(path)}.writing-{os.getpid()}")
    try:
        if path.endswith(".zarr"):
            with warnings.catch_warnings():
                # zarr 3 warns that string coords ("state") and consolidated metadata are not in
                # the v3 spec yet; xarray reads both back
                warnings.filterwarnings("ignore", message=".*Zarr V3 specification")
                warnings.filterwarnings("ignore", message="Consolidated metadata")
                ds.to_zarr(tmp, mode="w")
            if os.path.isdir(path):
                old = tmp + ".old"
                os.rename(path, old)
                os.rename(tmp, path)
                shutil.rmtree(old)
            else:
                os.replace(tmp, path)
        else:
            ds.to_netcdf(tmp)
            os.replace(tmp, path)
    finally:
        if os.path.isdir(tmp):
            shutil.rmtree(tmp, ignore_errors=True)
        elif os.path.exists(tmp):
            os.remove(tmp)
    return path


def _title(ds, shown) -> str:
    """eps, tf, the number of initial conditions and the grid values held fixed in a plot."""
    run = json.loads(ds.attrs["config"])["run"] if "config" in ds.attrs else {}
    fixed = ", ".join(f"{k}={float(ds[k].values[0]):g}" for k in GRID_KEYS if k not in shown)
    return (f"eps={run.get('eps', float('nan')):g}, tf={run.get('tf', float('nan')):g} s, "
            f"{ds.sizes['ic']} ICs" + (f", {fixed}" if fixed else ""))


def plot_landscape(ds, out_dir: str, peak_control_bound: float | None = None) -> list:
    """Heatmaps of hitting_time_max over each 2-D slice with two varying axes, line plots for one
    varying axis; the paper's point is marked where it lies in the grid's range, and the best point
    (best_point under ``peak_control_bound``) where it lies in the slice. Titles give eps, tf, the
    number of initial conditions and the grid values held fixed; the line plot also draws each
    point's q90 order-statistic interval."""
    import matplotlib.pyplot as plt

    varying = [k for k in GRID_KEYS if ds.sizes[k] > 1]
    os.makedirs(out_dir, exist_ok=True)
    paths = []
    worst = ds["hitting_time_max"]
    best = best_point(ds, peak_control_bound)
    if len(varying) == 1:
        k = varying[0]
        fig, ax = plt.subplots(figsize=(6, 4))
        ax.plot(ds[k], worst.squeeze(), "o-", label="worst case (max over ICs)")
        if "hitting_time_q90" in ds:
            q = ds["hitting_time_q90"].squeeze().values
            lo = ds["hitting_time_q90_low"].squeeze().values
            hi = ds["hitting_time_q90_high"].squeeze().values
            hi = np.where(np.isfinite(hi), hi, q)      # an unbounded end is not drawn
            ok = np.isfinite(q)
            ax.errorbar(ds[k].values[ok], q[ok], yerr=[q[ok] - lo[ok], np.maximum(hi[ok] - q[ok], 0)],
                        fmt="s", ms=3, color="gray", capsize=2, label=f"q{QUANTILE:g}, {CONFIDENCE:.0%} interval")
        ax.axvline(PAPER_VALUES[k], color="r", ls=":", label="paper")
        if best["found"]:
            ax.plot(best["params"][k], best["hitting_time_max"], "wX", mec="k", ms=11, label="best")
        ax.set_xlabel(k)
        ax.set_ylabel("worst-case hitting time [s]")
        ax.set_title(_title(ds, {k}), fontsize=9)
        ax.legend(fontsize=7)
        paths.append(os.path.join(out_dir, f"landscape_{k}.png"))
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)
    for i, a in enumerate(varying):
        for b in varying[i + 1:]:
            others = {k: 0 for k in varying if k not in (a, b)}
            sl = worst.isel(others).squeeze()
            sl = sl.transpose(b, a) if sl.dims[0] != b else sl
            fig, ax = plt.subplots(figsize=(6, 5))
            vals = np.where(np.isfinite(sl.values), sl.values, np.nan)
            im = ax.pcolormesh(ds[a], ds[b], vals, shading="auto")
            fig.colorbar(im, ax=ax, label="worst-case hitting time [s] (blank: not all converged)")
            ax.plot(PAPER_VALUES[a], PAPER_VALUES[b], "r*", ms=12, label="paper")
            in_slice = best["found"] and all(
                best["params"][k] == float(ds[k].values[0]) for k in others)
            if in_slice:
                ax.plot(best["params"][a], best["params"][b], "wX", mec="k", ms=12,
                        label=f"best, {best['hitting_time_max']:.1f} s")
            for name, setter in ((a, ax.set_xscale), (b, ax.set_yscale)):
                v = ds[name].values
                if v.max() / v.min() >= 10:    # a log-spaced axis reads better on a log scale
                    setter("log")
            ax.set_xlabel(a)
            ax.set_ylabel(b)
            ax.set_title(_title(ds, {a, b}) + (f"\nfixed at index 0: {', '.join(others)}" if others else ""),
                         fontsize=9)
            ax.legend(loc="upper right", fontsize=8)
            paths.append(os.path.join(out_dir, f"landscape_{a}_{b}.png"))
            fig.savefig(paths[-1], dpi=110)
            plt.close(fig)
    return paths
