"""plan_sweep(): what a sweep will take, worked out from its config alone, before anything is sampled,
compiled or written: trajectories, chunks, steps, memory and the size of what it writes. run_sweep
refuses from it what cannot fit this machine or the engine's int32 step counters, naming the
parameter to change and giving the estimate."""

from __future__ import annotations

import math
import os

import numpy as np

from .. import _checks
from ._config import DEFAULT_CHUNK_SIZE, GRID_KEYS, SweepConfig
from ._store import MARKER, READ_TRAJECTORIES, VARIABLES

TRAJECTORY_BYTES = sum(np.dtype(d).itemsize for d, _fill in VARIABLES.values())
# summarising a block of whole grid points: the block as read (whole chunks at its two ends), and
# the summaries' temporaries (masks, the hitting times censored, sorted) of about as much again twice
BLOCK_BYTES_PER_TRAJECTORY = 3 * TRAJECTORY_BYTES
# per grid point: a dozen float64 summaries, the Dataset's and the writer's copies of them
SUMMARY_BYTES_PER_POINT = 8 * 12 * 3
# the Floquet rates (rsjax.floquet) build a fine step grid for every point of a call (two halves of
# 4096 cells, several float64 arrays each: about half a MiB a point), so the sweep calls it on
# blocks of FLOQUET_BLOCK points; two float64 rates per point are kept
FLOQUET_BLOCK = 1024
FLOQUET_BYTES_PER_CALL_POINT = 1 << 19
FLOQUET_BYTES_PER_POINT = 16
# the initial conditions (5 float64 each) are held as sampled, hashed into the config key (a copy
# of their bytes) and pickled for every worker: three copies on the driver
IC_COPIES = 3
# per-trajectory arrays up to this size are assembled in memory (NumPy, as a small sweep's user
# expects); above it the output is assembled block by block, its per-trajectory variables Dask
# arrays read from the store (checked against its checksums) while the output is written
EAGER_BYTES = 1 << 30
# per chunk on the driver: its done flag and its place in the pending list; with Dask, a future
# and the scheduler's task state (a few kB, as Dask's own docs put a task's overhead)
BOOKKEEPING_LOCAL = 16
BOOKKEEPING_DASK = 4096


def _have_dask() -> bool:
    try:
        import dask.array  # noqa: F401
    except ImportError:
        return False
    return True


def _ic_count(ic: dict) -> int:
    if ic["kind"] == "file":
        from ._config import initial_conditions

        return len(initial_conditions(ic))  # a file's count is its length; it is read once here
    return int(ic["count"])


def _engine_bytes(lanes: int) -> int:
    """What simulate() plans for one batch of ``lanes`` with the sweep's Options (no stored
    trajectory): the carry and its copies (64 numbers a lane) and the recorded periods, counted
    three times, as simulate counts it."""
    from .._options import Options

    return int(3 * 8 * (64 + Options().record_periods) * lanes)


def _free_files(path: str) -> int | None:
    """How many more files the file system of ``path`` (or its nearest existing parent) can hold;
    None where it does not say (some report 0 free inodes and have no limit)."""
    above = os.path.abspath(path)
    while not os.path.exists(above):
        above = os.path.dirname(above)
    try:
        st = os.statvfs(above)
    except (OSError, AttributeError):
        return None
    return int(st.f_favail) if st.f_files else None


def _steps(run: dict, T: np.ndarray) -> tuple:
    """(steps per period (None with tol), the most steps a trajectory takes), each checked against
    the engine's int32 counters and named by its TOML key. The values themselves were checked
    where the config was read (SweepConfig): here only what they make together."""
    t_min, t_max = float(T.min()), float(T.max())
    tf = run["tf"]
    if run.get("tol") is None:
        from .._params import steps_per_period

        _checks.step_grid(tf, run["dt"], T, names=("run.tf", "run.dt", "grid.T"))  # the TOML keys
        n_p = steps_per_period(t_max, run["dt"])
        if n_p > _checks.MAX_STEPS:
            raise ValueError(
                f"run.dt: {run['dt']:g} s gives {n_p} steps per period at T = {t_max:g}, more "
                "than 2^31 steps (the engine counts them in int32)"
            )
        # the shortest T steps at T / n_p, below dt where the periods differ
        h_min = t_min / n_p
        _checks.step_count(tf, h_min, name="run.tf")
    else:
        from .._engine import H_MAX

        n_p = None
        # the adaptive path chooses its own steps: the plan counts them at its longest step, which
        # must leave the int32 counters room
        h_min = t_min * H_MAX
        _checks.step_count(tf, h_min, name="run.tol")
    return n_p, int(math.ceil(tf / h_min - 1e-9))


def plan_sweep(
    cfg,
    chunk_size: int | None = None,
    *,
    executor: str = "local",
    scheduler: str | None = None,
    workers: int | None = None,
    store: str | None = None,
    output: str | None = None,
) -> dict:
    """The plan of a sweep, from its config alone (nothing is sampled, compiled or written).

    Returns a dict: ``grid_points``, ``initial_conditions``, ``trajectories``, ``chunk_size``,
    ``chunks``, ``steps_per_period`` (None with tol), ``steps_per_trajectory`` (the most, at the
    shortest T), ``memory`` (bytes on the driver: ``initial_conditions``, ``chunk`` (the engine on
    one chunk, per worker with Dask), ``assembly`` (building the output), ``chunks`` (keeping track
    of them), ``total``), ``assembly``
    ("in memory" or "streamed": whether the per-trajectory arrays are held whole), ``output_bytes``
    and ``store_bytes`` (uncompressed), ``store_files``.

    Raises ValueError, naming the parameter and giving the estimate, for what run_sweep would
    refuse: more steps than the engine's int32 counters hold, more memory than half of this
    machine's (rsjax._checks.memory), or (given the ``store`` and ``output`` paths) more chunk files
    than the store's file system has room for, or more bytes than the free bytes of their file
    systems (the output whole, the store uncompressed where it is not there yet: an upper bound,
    both added up where they share a file system; rsjax._checks.disk_space)."""
    from ._executors import EXECUTORS

    cfg = SweepConfig.from_dict(cfg)
    _checks.choice("executor", executor, EXECUTORS)
    if workers is not None:
        _checks.integer("workers", workers)
    return make_plan(cfg, requested_chunk_size(cfg, chunk_size), executor, scheduler, workers, store, output)


def requested_chunk_size(cfg: SweepConfig, chunk_size: int | None) -> int:
    """The chunk size asked for: ``chunk_size`` (checked here), else the config's (checked where
    it was read), else DEFAULT_CHUNK_SIZE."""
    if chunk_size is not None:
        return _checks.integer("chunk_size", chunk_size)
    return int(cfg["run"].get("chunk_size", DEFAULT_CHUNK_SIZE))


def make_plan(
    cfg: SweepConfig,
    requested: int,
    executor: str,
    scheduler: str | None,
    workers: int | None,
    store: str | None,
    output: str | None,
) -> dict:
    """plan_sweep of arguments already checked (run_sweep's, plan_sweep's): the same dict, the same
    refusals of what cannot fit."""
    run = cfg["run"]
    axes = [np.asarray(cfg["grid"][k], dtype=np.float64) for k in GRID_KEYS]
    n_points = int(np.prod([len(a) for a in axes]))
    n_ic = _ic_count(cfg["initial_conditions"])
    n_total = n_points * n_ic
    cs = min(requested, n_total)
    n_chunks = -(-n_total // cs)
    n_p, steps = _steps(run, axes[3])
    m = _memory(n_points, n_ic, cs, n_chunks, run["floquet"], executor, scheduler, workers)
    plan = {
        "grid_points": n_points,
        "initial_conditions": n_ic,
        "trajectories": n_total,
        "chunk_size": cs,
        "chunks": n_chunks,
        "steps_per_period": n_p,
        "steps_per_trajectory": steps,
        "memory": {k: m[k] for k in ("initial_conditions", "chunk", "assembly", "chunks", "total")},
        "assembly": "streamed" if m["streamed"] else "in memory",
        "output_bytes": m["per_trajectory"] + n_points * 8 * (14 if run["floquet"] else 12) + 40 * n_ic,
        "store_bytes": m["per_trajectory"] + MARKER * n_chunks,
        "store_files": (len(VARIABLES) + 1) * n_chunks,
    }
    from_file = cfg["initial_conditions"]["kind"] == "file"
    _check_memory(plan, m, "initial_conditions.path" if from_file else "initial_conditions.count")
    _check_room(plan, store, output)
    return plan


def _memory(n_points, n_ic, cs, n_chunks, floquet, executor, scheduler, workers) -> dict:
    """The driver's bytes, by part: ``initial_conditions``, ``chunk`` (the engine on one chunk),
    ``local_chunks`` (the chunks computed on this machine at once), ``assembly`` (building the
    output; ``summaries`` its per-point part, ``block`` the trajectories of a summarised block),
    ``chunks`` (keeping track of them) and their ``total``; ``per_trajectory``, the bytes of the
    per-trajectory variables, and whether they are ``streamed`` (not held whole)."""
    n_total = n_points * n_ic
    m = {"initial_conditions": IC_COPIES * 5 * 8 * n_ic, "chunk": _engine_bytes(cs)}
    m["per_trajectory"] = TRAJECTORY_BYTES * n_total
    m["streamed"] = m["per_trajectory"] > EAGER_BYTES and _have_dask()
    # a block is whole grid points, at least one chunk, at least READ_TRAJECTORIES
    m["block"] = -(-max(READ_TRAJECTORIES, cs, n_ic) // n_ic) * n_ic + 2 * cs
    m["summaries"] = n_points * (SUMMARY_BYTES_PER_POINT + (FLOQUET_BYTES_PER_POINT if floquet else 0))
    if floquet:
        m["summaries"] += FLOQUET_BYTES_PER_CALL_POINT * min(n_points, FLOQUET_BLOCK)
    m["assembly"] = BLOCK_BYTES_PER_TRAJECTORY * min(m["block"], n_total) + m["summaries"]
    if not m["streamed"]:  # held whole, and one variable encoded as written
        m["assembly"] += m["per_trajectory"] + 8 * n_total
    m["local_chunks"] = m["chunk"] if executor == "local" else 0
    if executor == "dask" and scheduler is None:  # a LocalCluster's workers share this machine
        from .._runtime import usable_cores

        m["local_chunks"] = m["chunk"] * min(workers or usable_cores(), n_chunks)
    # the driver keeps a few numbers per chunk (done, pending); with Dask, a future per chunk and
    # its task on the scheduler
    m["chunks"] = n_chunks * (BOOKKEEPING_DASK if executor == "dask" else BOOKKEEPING_LOCAL)
    m["total"] = m["initial_conditions"] + m["local_chunks"] + m["assembly"] + m["chunks"]
    return m


def _check_memory(plan: dict, m: dict, ic_name: str) -> None:
    """The total against this machine's memory (rsjax._checks.memory), naming the parameter of
    the part that dominates (``ic_name``: the config key of the initial conditions)."""
    n_points, n_ic, cs = plan["grid_points"], plan["initial_conditions"], plan["chunk_size"]
    n_total, n_chunks = plan["trajectories"], plan["chunks"]
    if n_ic >= max(READ_TRAJECTORIES, cs):
        block_name = ic_name
    elif cs >= READ_TRAJECTORIES:
        block_name = "chunk_size"
    else:
        block_name = "grid"
    parts = {ic_name: m["initial_conditions"], "chunk_size": m["local_chunks"] + m["chunks"], block_name: 0}
    parts["grid"] = m["summaries"]
    parts[block_name] += BLOCK_BYTES_PER_TRAJECTORY * min(m["block"], n_total)
    if not m["streamed"]:
        parts["grid" if n_points >= n_ic else ic_name] += m["per_trajectory"] + 8 * n_total
    name = max(parts, key=lambda k: parts[k])
    hint = (
        ""
        if m["streamed"] or m["per_trajectory"] <= EAGER_BYTES
        else '; with Dask installed (pip install "rsjax[distributed]") the output is assembled block '
        "by block instead of whole"
    )
    _checks.memory(
        name,
        m["total"],
        f"{n_points} grid points x {n_ic} initial conditions ({n_total} trajectories) in "
        f"{n_chunks} chunks of {cs} ({_gib(m['initial_conditions'])} for the initial conditions, "
        f"{_gib(m['local_chunks'])} for the engine, {_gib(m['chunks'])} to keep track of the "
        f"chunks, {_gib(m['assembly'])} to assemble the output){hint}",
    )


def _check_room(plan: dict, store, output) -> None:
    """The output and the store against the free bytes of their file systems, and the store's
    chunk files against its free inodes (rsjax._checks.disk_space)."""
    _checks.disk_space(
        [
            ("output.path", output, plan["output_bytes"] if output is not None else 0, "the output"),
            (
                "store",
                store,
                plan["store_bytes"] if store is not None and not os.path.exists(store) else 0,
                "the chunk store (uncompressed)",
            ),
        ]
    )
    if store is not None:
        free = _free_files(store)
        if free is not None and plan["store_files"] > free:
            raise ValueError(
                f"chunk_size: {plan['chunks']} chunks of {plan['chunk_size']} make a chunk store of "
                f"{plan['store_files']} files, more than the {free} its file system has "
                "room for; choose a larger chunk size"
            )


def _gib(n: float) -> str:
    for unit, size in (("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= size:
            return f"{n / size:.3g} {unit}"
    return f"{int(n)} B"


def describe(plan: dict) -> str:
    """The plan in a few lines, for --dry-run and the debug log."""
    m = plan["memory"]
    steps = (
        f"{plan['steps_per_period']} steps per period"
        if plan["steps_per_period"] is not None
        else "steps chosen per trajectory from tol"
    )
    return (
        f"plan: {plan['grid_points']} grid points x {plan['initial_conditions']} initial conditions = "
        f"{plan['trajectories']} trajectories in {plan['chunks']} chunks of {plan['chunk_size']}; "
        f"{steps}, at most {plan['steps_per_trajectory']} steps per trajectory\n"
        f"plan: memory {_gib(m['total'])} ({_gib(m['initial_conditions'])} initial conditions, "
        f"{_gib(m['chunk'])} per chunk in the engine, {_gib(m['assembly'])} for the output "
        f"assembly, {plan['assembly']})\n"
        f"plan: output about {_gib(plan['output_bytes'])}, chunk store about "
        f"{_gib(plan['store_bytes'])} in {plan['store_files']} files (uncompressed)"
    )
