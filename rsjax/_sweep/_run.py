"""run_sweep(): plan the run (refusing what cannot fit), open (or resume) and lock the store, check
the chunks already done against their checksums, run the pending and damaged chunks on an executor,
then build the Dataset from checked chunks and write it."""

from __future__ import annotations

import json
import logging
import os
import time

import numpy as np

from .. import _checks
from .._params import steps_per_period
from ._config import (
    GRID_KEYS,
    SweepConfig,
    config_hash,
    initial_conditions,
    output_path,
    sweep_shape,
)
from ._dataset import build_dataset
from ._io import write


def _check_apart(store: str, output: str) -> None:
    """The store must survive the output's write (a rename over the output path) and the output
    must survive the store's --overwrite: neither may be the other, or inside it."""
    s, o = os.path.realpath(store), os.path.realpath(output)
    if s == o:
        raise ValueError(f"store: {store!r} is the output path; the store must be elsewhere")
    if s.startswith(o + os.sep):
        raise ValueError(
            f"store: {store!r} is inside the output {output!r}, which is replaced when "
            "it is written; the store must be elsewhere"
        )
    if o.startswith(s + os.sep):
        raise ValueError(f"store: {store!r} holds the output {output!r}; the store must be elsewhere")


MAX_LISTED = 10  # damaged chunks named one line each; more are counted in one line


def run_sweep(
    cfg: dict | SweepConfig,
    *,
    output: str | None = None,
    store: str | None = None,
    chunk_size: int | None = None,
    executor: str = "local",
    scheduler: str | None = None,
    workers: int | None = None,
    overwrite: bool = False,
    progress: bool = False,
    retries: int = 3,
    log=None,
    on_start=None,
):
    """Evaluate the grid in chunks of ``chunk_size`` trajectories; returns the xarray Dataset.

    output: write the Dataset there at the end (.nc or .zarr); checked for writability first.
    store: the resumable chunk store (Zarr); default beside ``output`` (``NAME.chunks.zarr``), or in
        memory when neither is given. Chunks already done there are skipped; a store made by a
        different config is refused unless ``overwrite``. The run holds a lock on the store
        (``STORE.lock``) from start to finish: a store another live run holds is refused, naming
        its PID and host, also with ``overwrite``.
    executor: "local" (this process, sharded over its JAX devices) or "dask" (``scheduler``: a Dask
        scheduler address; else a LocalCluster of ``workers`` spawned processes).
    progress: a tqdm bar over the chunks; log: a callable taking one-line notes (resume, chunking,
        each damaged chunk recomputed); on_start: called with the plan (plan_sweep's dict) once
        everything is checked and the store is open, before any chunk is computed (the CLI's
        "sweep: ..." line, never before a refusal). The plan (plan_sweep) goes to the "rsjax" logger at debug
        level, and what cannot fit is refused before any work.

    Every chunk carries checksums of its data; before the output is assembled every chunk is
    checked done and matching them. One that is not (a file deleted, truncated, swapped or
    corrupted) is recomputed, with one line naming it; where that cannot be done the run stops with
    StoreDamaged (an OSError) naming the chunk. The result is bit-for-bit the same whatever the
    chunk size, the executor, how often the run was interrupted and resumed, or what was healed.
    """
    from ._plan import describe, make_plan

    cfg = SweepConfig.from_dict(cfg)
    log = log or (lambda msg: None)
    requested, store = _check_arguments(
        cfg, chunk_size, executor, scheduler, workers, overwrite, progress, retries, output, store
    )
    # before anything is sampled, compiled or written: refuses what cannot fit
    planned = make_plan(cfg, requested, executor, scheduler, workers, store, output)
    logging.getLogger("rsjax").debug(describe(planned))

    t0 = time.perf_counter()
    plan, cstore, shape = _open(cfg, store, requested, overwrite)
    try:
        if on_start is not None:
            on_start(planned)
        _note_devices(executor, log)
        asked = min(requested, plan.n_total)
        if cstore.chunk_size != asked:
            log(f"store: resuming {store} with its chunk size {cstore.chunk_size} (not {asked})")

        def execute(chunks, on_done):
            if executor == "dask":
                from ._executors import run_dask

                run_dask(plan, cstore, chunks, on_done, scheduler=scheduler, workers=workers, retries=retries)
            else:
                from ._executors import run_local

                run_local(plan, cstore, chunks, on_done)

        _compute(cstore, plan.n_total, execute, store, progress, log)
        ds = build_dataset(cfg, cstore, plan.x0, shape, plan.axes, plan.steps_per_period)
        ds.attrs["elapsed_s"] = time.perf_counter() - t0
        if output is not None:
            _write_output(ds, output, cstore.n_chunks, store)
    finally:
        cstore.close()
    return ds


def _check_arguments(
    cfg, chunk_size, executor, scheduler, workers, overwrite, progress, retries, output, store
):
    """run_sweep's own arguments, checked before the plan: returns the chunk size asked for and the
    store (default beside the output)."""
    from ._executors import EXECUTORS
    from ._plan import requested_chunk_size
    from ._store import default_store_path

    _checks.choice("executor", executor, EXECUTORS)
    _checks.boolean("overwrite", overwrite)
    _checks.boolean("progress", progress)
    _checks.integer("retries", retries, minimum=0)
    if executor == "local" and (scheduler is not None or workers is not None):
        raise ValueError(f"{'scheduler' if scheduler is not None else 'workers'}: only for executor 'dask'")
    if scheduler is not None and workers is not None:
        raise ValueError("workers: sets the size of a local Dask cluster; not with a scheduler address")
    if workers is not None:
        _checks.integer("workers", workers)
    if scheduler is not None and not isinstance(scheduler, str):
        raise ValueError(f"scheduler: must be an address such as 'tcp://host:8786', got {scheduler!r}")
    if executor == "dask":
        from ._executors import _import_distributed

        _import_distributed()
    requested = requested_chunk_size(cfg, chunk_size)
    if output is not None:
        _checks.writable(output_path(output, "output"), "output")
        store = store or default_store_path(output)
    if store is not None:
        _checks.writable(store, "store", directory=True)
        if output is not None:
            _check_apart(store, output)
    elif executor == "dask":
        raise ValueError("store: the dask executor needs a store path (or an output) every worker can reach")
    return requested, store


def _open(cfg, store, requested: int, overwrite: bool):
    """Sample the initial conditions, fix the step grid and open (or resume) the chunk store under
    the config's hash: returns the ChunkPlan the executors run, the store and the sweep's shape."""
    from ._executors import ChunkPlan
    from ._store import ChunkStore

    x0 = initial_conditions(cfg["initial_conditions"])
    shape = sweep_shape(cfg, x0)
    n_total = int(np.prod(shape))
    run = cfg["run"]
    axes = tuple(np.asarray(cfg["grid"][k], dtype=np.float64) for k in GRID_KEYS)
    tol = run.get("tol")
    # dt: the steps per period are shared by a batch, so they are fixed from the whole grid (the
    # plan checked them against the int32 step counter); tol: each trajectory's own
    n_p = steps_per_period(float(axes[3].max()), run["dt"]) if tol is None else None
    cstore = ChunkStore.open(
        store,
        config_hash=config_hash(cfg, x0, n_p),
        n_total=n_total,
        chunk_size=min(requested, n_total),
        overwrite=overwrite,
        attrs={
            "config": json.dumps(cfg.to_dict()),
            "shape": list(shape),
            "steps_per_period": None if n_p is None else int(n_p),
        },
    )
    plan = ChunkPlan(
        x0=x0,
        axes=axes,
        eps=run["eps"],
        tf=run["tf"],
        dt=run["dt"],
        dtype=run["dtype"],
        steps_per_period=n_p,
        chunk_size=cstore.chunk_size,
        n_total=n_total,
        tol=tol,
        near_miss_margin=run["near_miss_margin"],
        store_id=cstore.store_id,
    )
    return plan, cstore, shape


def _note_devices(executor: str, log) -> None:
    if executor == "local":
        import jax

        if len(jax.devices()) == 1:
            log(
                "note: one JAX device: the engine compiles differently on one device, so the last "
                "bits differ from runs on two or more (rsjax.use_all_cores(2) before any JAX work)"
            )


def _compute(cstore, n_total: int, execute, store, progress: bool, log) -> None:
    """Every chunk not done (or done but not matching its checksums) computed with ``execute``,
    then read back: one that does not check out is recomputed once, and StoreDamaged if again."""
    from ._store import StoreDamaged

    done = cstore.done()
    # the chunks marked done, each against its checksums: what does not check out is redone
    damaged = {**cstore.bad_markers, **cstore.check(np.flatnonzero(done))}
    _heal(cstore, damaged, log)
    done[list(damaged)] = False
    pending = np.flatnonzero(~done)  # an array, not a list: a sweep may have many chunks
    if done.all():
        log(f"store: all {cstore.n_chunks} chunks already done in {store}; nothing to compute")
    elif done.any():
        log(f"store: {int(done.sum())} of {cstore.n_chunks} chunks already done in {store}; resuming")

    def size(chunks):
        lo = np.asarray(chunks, dtype=np.int64) * cstore.chunk_size
        return int((np.minimum(lo + cstore.chunk_size, n_total) - lo).sum())

    chunks_done = [int(done.sum())]  # the bar's postfix: chunks done of n_chunks
    bar = _progress_bar(n_total, n_total - size(pending), cstore.n_chunks, chunks_done[0], progress)

    def on_done(i):
        chunks_done[0] += 1
        bar.set_postfix_str(f"{chunks_done[0]}/{cstore.n_chunks} chunks", refresh=False)
        bar.update(size([i]))

    try:
        execute(pending, on_done)
        # what was just written, read back: a chunk that does not check out is redone once
        fresh = cstore.check(pending)
        if fresh:
            chunks_done[0] -= len(fresh)
            bar.update(-size(list(fresh)))
            _heal(cstore, fresh, log)
            execute(sorted(fresh), on_done)
            still = cstore.check(sorted(fresh))
            if still:
                i = min(still)
                raise StoreDamaged(
                    f"store: {cstore.damage_message(i, still[i])}, again after recomputing it: "
                    "what is written there does not read back (a failing disk, or another "
                    "process writing into the store)"
                )
    finally:
        bar.close()


def _write_output(ds, output: str, n_chunks: int, store) -> None:
    try:
        write(ds, output)
    except OSError as e:
        why = _write_error(e, output)
        raise OSError(
            e.errno,
            f"output.path: writing {output!r} failed ({why}); all "
            f"{n_chunks} chunks are complete in {store}, and a rerun "
            f"writes the output from them",
        ) from e


def _write_error(e: OSError, path: str) -> str:
    """What a failed write of ``path`` was: netCDF/HDF5 report a full disk as other errors
    ("Permission denied", "HDF error"), so a file system left without room says so itself."""
    import errno
    import shutil

    why = e.strerror or str(e)
    if e.errno != errno.ENOSPC:
        try:
            free = shutil.disk_usage(os.path.dirname(os.path.abspath(path))).free
        except OSError:
            free = None
        if free is not None and free < (1 << 20):
            why = f"No space left on device: {free} bytes free on its file system; reported as: {why}"
    return why


def _heal(cstore, damaged: dict, log) -> None:
    """Name each damaged chunk in one line and mark it pending again, so that a kill before it is
    recomputed leaves it to the rerun."""
    for k, i in enumerate(sorted(damaged)):
        if k < MAX_LISTED:
            log(f"store: {cstore.damage_message(i, damaged[i])}; recomputing it")
        elif k == MAX_LISTED:
            log(f"store: {len(damaged) - MAX_LISTED} more damaged chunks; recomputing them")
        cstore.unmark(i)


def _progress_bar(total, initial, n_chunks, chunks_done, enabled):
    from tqdm import tqdm

    # the bar counts trajectories, so its rate is trajectories per second and its ETA follows the
    # work left, whatever the chunk size; the chunks done are its postfix
    bar = tqdm(
        total=total,
        initial=initial,
        unit="traj",
        unit_scale=total >= 100_000,
        desc="sweep",
        disable=not enabled,
        dynamic_ncols=True,
        smoothing=0.1,
    )
    bar.set_postfix_str(f"{chunks_done}/{n_chunks} chunks", refresh=False)
    return bar
