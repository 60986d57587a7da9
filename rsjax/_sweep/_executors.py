"""Running the chunks of a sweep: what one chunk is (ChunkPlan, compute_chunk), and the executors
that run the pending ones, in this process ("local") or on Dask distributed workers ("dask").

Determinism. A trajectory's result must not depend on which chunk, which batch or which machine
computed it. The engine guarantees part of it: lanes are independent, and its per-lane arithmetic is
the same whatever the batch size, on any number of devices >= 2 (checked in tests/sweep/test_store.py).
Two things would still break it, and are fixed here:
- the steps per period are shared by a batch and follow its largest T, so they are fixed from the
  whole grid, not from the chunk (with ``[run] tol`` instead of dt, each trajectory's step follows
  from tol and its own T alone, and its refinement from its own runs: simulate(tol=) is then given
  no steps per period);
- a batch on one device compiles to a different program (shard_map over one device is inlined)
  whose last bits differ, so Dask workers ask for at least two CPU devices (the engine itself uses
  every device, also for a batch smaller than the device count).
The last, shorter chunk reuses the compiled kernels of the others: they have fixed sizes, which every
batch shares.
"""

from __future__ import annotations

import dataclasses
import errno
import os
import time

import numpy as np

from .._runtime import usable_cores
from ._store import ChunkStore, chunk_bounds

EXECUTORS = ("local", "dask")


@dataclasses.dataclass(frozen=True)
class ChunkPlan:
    """Everything a worker needs to compute any chunk: small, picklable, the same for every chunk."""

    x0: np.ndarray  # (n_ic, 5)
    axes: tuple  # the grid values of k_u, k_v, M, T
    eps: float
    tf: float
    dt: float | None  # None with tol
    dtype: str
    steps_per_period: int | None  # from the largest T of the whole grid; None with tol
    chunk_size: int
    n_total: int
    near_miss_margin: float  # Options.near_miss_margin (the sweep's run.near_miss_margin)
    tol: float | None = None  # simulate(tol=): each trajectory's step from tol and its own T
    store_id: str | None = None  # the store this plan writes into (ChunkStore.attach checks it)

    def bounds(self, i: int) -> tuple[int, int]:
        return chunk_bounds(i, self.chunk_size, self.n_total)


def compute_chunk(plan: ChunkPlan, i: int) -> dict:
    """Simulate chunk ``i``: flat trajectories lo..hi of the (k_u, k_v, M, T, ic) grid in C order."""
    from .._params import Params
    from .._simulate import Options, simulate

    lo, hi = plan.bounds(i)
    t = np.arange(lo, hi)
    point, ic = np.divmod(t, len(plan.x0))
    idx = np.unravel_index(point, tuple(len(a) for a in plan.axes))
    prm = [np.asarray(a, dtype=np.float64)[j] for a, j in zip(plan.axes, idx)]
    x = plan.x0[ic]
    options = Options(dtype=plan.dtype, share_params=False, near_miss_margin=plan.near_miss_margin)
    p = Params(*prm, eps=plan.eps)
    if plan.tol is None:
        options = dataclasses.replace(options, steps_per_period=plan.steps_per_period)
        sol = simulate(x, p, tf=plan.tf, dt=plan.dt, options=options)
    else:
        sol = simulate(x, p, tf=plan.tf, tol=plan.tol, options=options)
    return {
        "hitting_time": sol.hitting_time,
        "status": sol.status.astype(np.int8),
        "peak_control": sol.peak_control,
        "effort": sol.effort,
        "near_miss": sol.near_miss,
        "entry_margin": sol.entry_margin,
        "prior_margin": sol.prior_margin,
    }


class SweepIncomplete(OSError):
    """Writing the store failed mid-run (errno as the write's); every chunk marked done is kept."""


class ChunkFailed(RuntimeError):
    """A chunk failed on the Dask workers, retries spent, or the cluster went away; every chunk
    marked done is kept."""


def _kept(store: ChunkStore) -> str:
    try:
        n_done = int(store.done().sum())
    except Exception:  # the store itself is gone: say so rather than hide the first error
        return (
            f"the chunks marked done are kept in {store.path}, and a rerun of the same command "
            "resumes from them"
        )
    return (
        f"{n_done} of {store.n_chunks} chunks are complete and kept in "
        f"{store.path or 'the in-memory store'}, and a rerun of the same command resumes from them"
    )


def _write_failure(e: OSError, store: ChunkStore, i: int) -> SweepIncomplete:
    what = "disk full" if e.errno == errno.ENOSPC else (e.strerror or str(e))
    return SweepIncomplete(e.errno, f"store: {what} while writing chunk {i}; {_kept(store)}")


def run_local(plan: ChunkPlan, store: ChunkStore, pending, on_done) -> None:
    """One chunk after another in this process, sharded over its JAX devices."""
    for i in pending:
        i = int(i)
        data = compute_chunk(plan, i)
        try:
            store.mark_done(i, store.write_chunk(i, data))
        except OSError as e:
            raise _write_failure(e, store, i) from e
        on_done(i)


# ---------------------------------------------------------------------------------------- Dask


def _import_distributed():
    try:
        import dask
        import distributed
    except ImportError:
        raise ValueError(
            "executor: 'dask' needs Dask distributed: pip install \"rsjax[distributed]\""
        ) from None
    return dask, distributed


def local_cluster(n_workers: int):
    """A LocalCluster of ``n_workers`` single-threaded worker processes, spawned (JAX is not
    fork-safe: a forked child inherits its parent's runtime threads in an unknown state)."""
    dask, distributed = _import_distributed()
    with dask.config.set({"distributed.worker.multiprocessing-method": "spawn"}):
        return distributed.LocalCluster(
            n_workers=n_workers, threads_per_worker=1, processes=True, dashboard_address=None
        )


_WORKER_READY = False


def _worker_setup() -> None:
    """Once per worker process: CPU devices for the cores each task may use (at least two, see the
    module docstring), and the persistent compilation cache, before JAX starts its backend."""
    global _WORKER_READY
    if _WORKER_READY:
        return
    from .._runtime import enable_compilation_cache, use_all_cores

    try:
        from distributed import get_worker

        threads = max(1, int(get_worker().state.nthreads))
    except (ImportError, ValueError, AttributeError):
        threads = 1
    use_all_cores(max(2, usable_cores() // threads))
    enable_compilation_cache()
    _WORKER_READY = True


def _the_plan(plan: ChunkPlan) -> ChunkPlan:
    return plan


def dask_task(plan: ChunkPlan, store_path: str, i: int) -> tuple[int, bytes]:
    """On a worker: compute chunk ``i`` and write it into the shared store; returns the chunk and
    its checksums. The driver writes the done-marker once this returns, so a chunk whose worker
    dies is never marked and is redone."""
    _worker_setup()
    data = compute_chunk(plan, i)
    store = ChunkStore.attach(store_path, plan.store_id)
    return i, store.write_chunk(i, data)


# how long a LocalCluster of ours may have no worker before the run gives up: its nannies restart a
# dead worker within seconds, so a minute without one means they cannot. A cluster given by its
# scheduler address is waited for (its workers may still be queued by a batch system).
LOCAL_NO_WORKERS_S = 60.0
POLL_S = 1.0


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__


def run_dask(
    plan: ChunkPlan,
    store: ChunkStore,
    pending,
    on_done,
    *,
    scheduler: str | None = None,
    workers: int | None = None,
    retries: int = 3,
) -> None:
    """Farm the pending chunks out to Dask workers: connect to ``scheduler``, or start a LocalCluster
    of ``workers`` processes. A task that raises is retried ``retries`` times; a task whose worker
    dies is rescheduled by Dask itself (up to ``distributed.scheduler.allowed-failures`` times).

    The plan is a task of its own, not scattered data: Dask recomputes a task whose result died
    with its worker, but scattered data it cannot, so losing every worker that held a scattered
    plan cancelled the whole run ("already forgotten"). The nannies of a LocalCluster restart its
    dead workers; if the cluster is gone for good (the scheduler lost, or a LocalCluster with no
    worker for LOCAL_NO_WORKERS_S), ChunkFailed says so in one line, and the chunks marked done are
    kept for a rerun."""
    _dask, distributed = _import_distributed()
    if store.path is None:
        raise ValueError("store: the dask executor needs a store path that every worker can reach")
    pending = [int(i) for i in pending]
    if not pending:
        return
    client, cluster = _connect(distributed, scheduler, workers, len(pending))
    where = "the local Dask cluster" if cluster is not None else f"the Dask scheduler at {scheduler}"

    def gone(why):
        return ChunkFailed(f"lost {where} ({why}); {_kept(store)}")

    try:
        plan_f = client.submit(_the_plan, plan, pure=False)
        path = os.path.abspath(store.path)
        futures = {client.submit(dask_task, plan_f, path, i, retries=retries, pure=False): i for i in pending}
        try:
            _await_chunks(distributed, client, cluster, futures, store, on_done, gone)
        finally:
            try:
                client.cancel(list(futures) + [plan_f])
            except Exception:
                pass
    finally:
        _close(client, cluster)


def _connect(distributed, scheduler: str | None, workers: int | None, n_pending: int):
    """A client of the scheduler at ``scheduler``, or of a LocalCluster of ours (then also
    returned, to be closed after): at most one worker per pending chunk."""
    cluster = None
    if scheduler is None:
        cluster = local_cluster(min(workers or usable_cores(), n_pending))
    try:
        return distributed.Client(cluster if cluster is not None else scheduler), cluster
    except BaseException:
        if cluster is not None:
            cluster.close()
        raise


def _close(client, cluster) -> None:
    try:
        client.close()
    except Exception:
        pass
    if cluster is not None:
        try:
            cluster.close()
        except Exception:
            pass


def _await_chunks(distributed, client, cluster, futures: dict, store: ChunkStore, on_done, gone) -> None:
    """Wait for every chunk's future (future -> chunk), marking each chunk done as it finishes;
    between finishes, check that the cluster is still there. Whatever else goes wrong (the
    scheduler's connection closed, a cancelled future, a timeout) is ``gone(why)``."""
    remaining = set(futures)
    idle = {"since": None}  # when a LocalCluster of ours was first seen without a worker
    try:
        while remaining:
            try:
                done, _ = distributed.wait(list(remaining), timeout=POLL_S, return_when="FIRST_COMPLETED")
            except TimeoutError:
                done = set()
            for fut in done:
                remaining.discard(fut)
                _finish_chunk(fut, futures[fut], store, on_done, gone)
            if done or not remaining:
                continue
            _check_cluster(client, cluster, idle, gone)
    except (ChunkFailed, SweepIncomplete):
        raise
    except Exception as e:
        import concurrent.futures

        why = (
            "it cancelled the run's tasks"
            if isinstance(e, concurrent.futures.CancelledError)
            else _one_line(e)
        )
        raise gone(why) from e


def _finish_chunk(fut, i: int, store: ChunkStore, on_done, gone) -> None:
    """A finished future of chunk ``i``: its done-marker written, or why it failed raised."""
    if fut.status == "error":
        exc = fut.exception()
        if isinstance(exc, OSError):  # a worker's write failed, retries spent
            raise _write_failure(exc, store, i) from exc
        # e.g. KilledWorker: the chunk took down worker after worker (out of memory?)
        raise ChunkFailed(f"chunk {i} failed on the Dask workers ({_one_line(exc)}); {_kept(store)}") from exc
    if fut.status != "finished":  # cancelled: the scheduler dropped it
        raise gone(f"chunk {i}'s task was {fut.status}")
    j, marker = fut.result()
    try:
        store.mark_done(j, marker)
    except OSError as e:
        raise _write_failure(e, store, i) from e
    on_done(i)


def _check_cluster(client, cluster, idle: dict, gone) -> None:
    """The client still running, and a LocalCluster of ours not without a worker for longer than
    LOCAL_NO_WORKERS_S (``idle["since"]``: since when it has had none)."""
    if client.status not in ("running", "connecting"):
        raise gone(f"the client is {client.status}")
    if cluster is None:
        return
    n = len(client.scheduler_info().get("workers", {}))
    now = time.monotonic()
    if n:
        idle["since"] = None
    elif idle["since"] is None:
        idle["since"] = now
    elif now - idle["since"] > LOCAL_NO_WORKERS_S:
        raise gone(f"no worker for {LOCAL_NO_WORKERS_S:g} s")
