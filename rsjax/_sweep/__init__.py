"""Landscapes: grids of (k_u, k_v, M, T) evaluated on one seeded set of initial conditions, written
as an xarray Dataset (netCDF, or Zarr when installed) with per-point summaries and the config.

TOML schema (unknown keys are refused, naming the key):

    [grid]                 # each of k_u, k_v, M, T: a number, a list, or {start, stop, num, log = false}
    [initial_conditions]   # kind = "sphere" | "ball" | "file", radius, count, seed, path
    [run]                  # eps, tf, dt or tol, dtype, floquet (bool), peak_control_bound, chunk_size,
                           # near_miss_margin (all optional)
    [output]               # path, ending .nc or .zarr

``tol`` (seconds) replaces dt: each trajectory takes its own adaptive steps, certified by a second,
coarser run (simulate(tol=)); giving both is refused.

The flattened grid x initial conditions runs in chunks (_executors.py); each finished chunk goes to
a resumable Zarr chunk store beside the output (_store.py), locked by the running sweep, with the
checksums of its data in its done-marker; the Dataset is built from the store (_dataset.py) once
every chunk is done and checks out. plan_sweep (_plan.py) says what a sweep will take before it
starts, and run_sweep refuses from it what cannot fit.
"""

from ._config import (
    DEFAULT_CHUNK_SIZE,
    GRID_KEYS,
    SweepConfig,
    config_hash,
    initial_conditions,
    load_config,
    normalise,
)
from ._dataset import best_point, build_dataset
from ._executors import ChunkFailed, SweepIncomplete
from ._io import open_dataset, write
from ._plan import describe as describe_plan
from ._plan import plan_sweep
from ._run import run_sweep
from ._store import StoreBusy, StoreDamaged

__all__ = [
    "load_config",
    "normalise",
    "run_sweep",
    "plan_sweep",
    "describe_plan",
    "best_point",
    "build_dataset",
    "open_dataset",
    "write",
    "SweepConfig",
    "initial_conditions",
    "config_hash",
    "GRID_KEYS",
    "DEFAULT_CHUNK_SIZE",
    "StoreBusy",
    "StoreDamaged",
    "ChunkFailed",
    "SweepIncomplete",
]
