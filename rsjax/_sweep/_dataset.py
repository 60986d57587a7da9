"""The landscape Dataset from a complete chunk store: per-trajectory arrays on the (k_u, k_v, M, T, ic)
grid, per-point summaries with their uncertainty, the best point, and an atomic write."""

from __future__ import annotations

import os
import shutil
import warnings

import numpy as np

from .._params import Params
from .._status import Status
from ._config import GRID_KEYS, NEAR_MISS_MARGIN

def build_dataset(cfg, cstore, x0, shape, axes, n_p):
    """The landscape from a complete chunk store: per-trajectory arrays reshaped to
    (k_u, k_v, M, T, ic), then the per-point summaries and (optionally) the Floquet rates."""
    import xarray as xr

    from .._cf import annotate
    from .._version import __version__

    flat = cstore.read()
    ht, status, peak, effort, near, entry, prior = (
        flat[k].reshape(shape) for k in ("hitting_time", "status", "peak_control", "effort", "near_miss",
                                         "entry_margin", "prior_margin"))
    conv = status == Status.CONVERGED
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
            "failed_fraction": (GRID_KEYS, (status == Status.FAILED).mean(axis=-1)),
            "peak_control_max": (GRID_KEYS, peak.max(axis=-1)),
            "initial_state": (("ic", "state"), x0),
        },
        coords={**{k: axes[i] for i, k in enumerate(GRID_KEYS)}, "ic": np.arange(len(x0)),
                "state": ["x", "y", "z1", "z2", "z3"]},
    )
    if cfg["run"].get("floquet", True):
        from .._floquet import floquet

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
    annotate(ds, title="rsjax sweep: a landscape of the regulator's hitting times over (k_u, k_v, M, T)",
             config=cfg.to_dict())
    ds.attrs.update(rsjax_version=__version__,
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




def open_dataset(path, name: str = "landscape"):
    """A sweep output (.nc or .zarr) opened with xarray, or ValueError naming ``name``."""
    import xarray as xr

    if not isinstance(path, str) or not path.endswith((".nc", ".zarr")):
        raise ValueError(f"{name}: must be a .nc or .zarr sweep output, got {path!r}")
    try:
        ds = xr.open_zarr(path) if path.endswith(".zarr") else xr.open_dataset(path)
    except (OSError, ValueError, KeyError) as e:
        raise ValueError(f"{name}: cannot read {path!r} ({e})") from None
    if "hitting_time_max" not in ds:
        raise ValueError(f"{name}: {path!r} is not an rsjax sweep output")
    return ds
