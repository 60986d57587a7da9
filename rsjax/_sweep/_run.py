"""run_sweep(): plan the chunks, open (or resume) the store, run the pending chunks on an executor,
then build and write the Dataset."""

from __future__ import annotations

import json
import os
import time

import numpy as np

from .. import _checks
from .._params import steps_per_period
from ._config import (DEFAULT_CHUNK_SIZE, GRID_KEYS, NEAR_MISS_MARGIN, SweepConfig, config_hash,
                      initial_conditions, output_path, sweep_shape)
from ._dataset import build_dataset, write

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
    from ._store import ChunkStore, default_store_path

    cfg = SweepConfig.from_dict(cfg)
    log = log or (lambda msg: None)
    _checks.choice("executor", executor, EXECUTORS)
    _checks.boolean("overwrite", overwrite)
    _checks.integer("retries", retries, minimum=0)
    if executor == "local" and (scheduler is not None or workers is not None):
        raise ValueError(f"{'scheduler' if scheduler is not None else 'workers'}: only for executor 'dask'")
    if scheduler is not None and workers is not None:
        raise ValueError("workers: sets the size of a local Dask cluster; not with a scheduler address")
    if workers is not None:
        _checks.integer("workers", workers)
    if executor == "dask":
        from ._executors import _import_distributed

        _import_distributed()
    requested = chunk_size if chunk_size is not None else cfg["run"].get("chunk_size", DEFAULT_CHUNK_SIZE)
    requested = _checks.integer("chunk_size", requested)
    if output is not None:
        _checks.writable(output_path(output, "output"), "output")
        store = store or default_store_path(output)
    if store is not None:
        _checks.writable(store, "store", directory=True)
        if output is not None and os.path.abspath(store) == os.path.abspath(output):
            raise ValueError(f"store: {store!r} is the output path; the store must be elsewhere")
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
        _checks.times(run["tf"], run["dt"], axes[3])
        # dt: the steps per period are shared by a batch, so they are fixed from the whole grid
        n_p = steps_per_period(float(axes[3].max()), run["dt"])
        # the shortest T steps at T / n_p, below dt where the periods differ
        _checks.step_count(run["tf"], float(axes[3].min()) / n_p, name="run.tf")
    else:
        n_p = None     # tol: each trajectory's step follows from tol and its own T
    key = config_hash(cfg, x0, n_p)
    cs = min(requested, n_total)
    cstore = ChunkStore.open(store, config_hash=key, n_total=n_total, chunk_size=cs, overwrite=overwrite,
                             attrs={"config": json.dumps(cfg.to_dict()), "shape": list(shape),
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
    ds = build_dataset(cfg, cstore, x0, shape, axes, n_p)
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


