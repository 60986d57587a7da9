"""Faults injected into sweeps (issue 16): two writers on one store, damaged chunks, Dask workers and
clusters lost, temporary files left by dead processes, and runs too large to start.

One tiny sweep throughout: 2 x 2 grid points (k_u, T) x 6 initial conditions = 24 trajectories in
3 chunks of 8, so chunks split grid points and every chunk holds converged lanes. Every comparison
is of every variable's values, NaNs included (np.array_equal with equal_nan).

The JAX persistent compilation cache is a temporary folder of this module (RSJAX_CACHE_DIR for the
subprocesses and Dask workers), filled by this process, so each engine shape compiles once here.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import kill_hook
import numpy as np
import pytest

import rsjax
from rsjax import _checks
from rsjax._sweep import _dataset, _plan, load_config, plan_sweep, run_sweep
from rsjax._sweep import _store as store_mod
from rsjax._sweep._executors import ChunkFailed, local_cluster
from rsjax._sweep._store import HOST, ChunkStore, StoreBusy, StoreDamaged

CFG = """
[grid]
k_u = [3.0, 9.0]
k_v = 4.0
M = 1.5
T = [4.0, 6.0]
[initial_conditions]
kind = "sphere"
radius = 1.0
count = 6
seed = 0
[run]
tf = 150.0
dt = 0.05
floquet = false
chunk_size = 8
[output]
path = "out/sweep.nc"
"""
N_CHUNKS = 3
GiB = 2**30


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    e = dict(os.environ)
    e["RSJAX_CACHE_DIR"] = str(tmp_path_factory.mktemp("jax_cache"))
    return e


@pytest.fixture(scope="module", autouse=True)
def shared_cache(env):
    """This process fills the subprocesses' and workers' cache; the setting is restored after."""
    import jax
    from jax.experimental.compilation_cache import compilation_cache as cc

    old = (jax.config.jax_compilation_cache_dir, jax.config.jax_persistent_cache_min_compile_time_secs)
    cc.reset_cache()
    rsjax.enable_compilation_cache(env["RSJAX_CACHE_DIR"])
    yield
    cc.reset_cache()
    jax.config.update("jax_compilation_cache_dir", old[0])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", old[1])


@pytest.fixture(scope="module")
def config_path(tmp_path_factory):
    p = tmp_path_factory.mktemp("cfg") / "cfg.toml"
    p.write_text(CFG)
    return p


@pytest.fixture(scope="module")
def cfg(config_path):
    return load_config(str(config_path))


@pytest.fixture(scope="module")
def reference(cfg):
    """The undamaged, uninterrupted run, in memory."""
    return run_sweep(cfg)


@pytest.fixture(scope="module")
def finished(cfg, tmp_path_factory):
    """A finished store, copied by each test that damages one."""
    path = str(tmp_path_factory.mktemp("finished") / "s.chunks.zarr")
    run_sweep(cfg, store=path)
    return path


@pytest.fixture
def copy(finished, tmp_path):
    path = str(tmp_path / "s.chunks.zarr")
    shutil.copytree(finished, path)
    return path


def assert_same(a, b):
    assert sorted(a.variables) == sorted(b.variables)
    for name in a.variables:
        x, y = a[name].values, b[name].values
        assert x.dtype == y.dtype and x.shape == y.shape, name
        if x.dtype.kind in "fiub":
            assert np.array_equal(x, y, equal_nan=True), name
        else:
            assert (x == y).all(), name


def healed_chunks(lines):
    """The chunks named by "recomputing it" lines, each line checked to be one line."""
    out = []
    for line in lines:
        assert "\n" not in line
        if line.endswith("recomputing it"):
            out.append(int(line.split("chunk ", 1)[1].split()[0]))
    return sorted(out)


def chunk_file(store, name, i):
    return (
        os.path.join(store, name, "c", str(i))
        if name != "done"
        else os.path.join(store, "done", "c", str(i), "0")
    )


def flip(path):
    b = bytearray(open(path, "rb").read())
    b[len(b) // 2] ^= 0x10
    open(path, "wb").write(bytes(b))


def truncate(path):
    b = open(path, "rb").read()
    open(path, "wb").write(b[: len(b) // 2])


def swap(a, b):
    x, y = open(a, "rb").read(), open(b, "rb").read()
    open(a, "wb").write(y)
    open(b, "wb").write(x)


# --------------------------------------------------------------------------- damaged chunks

DAMAGE = {
    "deleted": (lambda s: os.remove(chunk_file(s, "hitting_time", 1)), [1]),
    "flipped": (lambda s: flip(chunk_file(s, "status", 2)), [2]),
    "swapped": (lambda s: swap(chunk_file(s, "peak_control", 0), chunk_file(s, "peak_control", 1)), [0, 1]),
    "truncated": (lambda s: truncate(chunk_file(s, "effort", 2)), [2]),
    "marker flipped": (lambda s: flip(chunk_file(s, "done", 1)), [1]),
    "marker truncated": (lambda s: truncate(chunk_file(s, "done", 0)), [0]),
}


@pytest.mark.parametrize("kind", DAMAGE)
def test_damaged_chunk_is_recomputed_bit_identical(kind, cfg, reference, copy):
    # before: a deleted chunk read back as fill values (NaN hitting times of "converged" lanes,
    # status 0), a swapped or flipped one as other numbers, a truncated one crashed in Zstd
    flat_ht = reference["hitting_time"].values.reshape(-1)
    assert np.isfinite(flat_ht[8:16]).any(), "chunk 1 must hold hitting times for the damage to matter"
    damage, chunks = DAMAGE[kind]
    damage(copy)
    lines = []
    ds = run_sweep(cfg, store=copy, log=lines.append)
    assert healed_chunks(lines) == chunks, lines
    assert_same(ds, reference)
    assert ChunkStore.attach(copy).check() == {}


def test_chunk_not_marked_done_is_never_assembled(cfg, reference, monkeypatch):
    # the store of issue 16 item 1: a chunk whose marker another run reset was assembled as status 0
    real = ChunkStore.mark_done
    skipped = []

    def lose_chunk_1_once(self, i, marker):
        if i == 1 and not skipped:
            skipped.append(i)
            return None
        return real(self, i, marker)

    monkeypatch.setattr(ChunkStore, "mark_done", lose_chunk_1_once)
    lines = []
    ds = run_sweep(cfg, log=lines.append)
    assert skipped == [1] and healed_chunks(lines) == [1]
    assert any("not marked done" in line for line in lines)
    assert_same(ds, reference)


def test_chunk_that_does_not_read_back_stops_naming_it(cfg, monkeypatch):
    # a store that keeps returning other bytes than were written (a failing disk): recomputed once,
    # then one line naming the chunk, never an output
    real = ChunkStore.write_chunk

    def corrupting(self, i, data, names=None):
        marker = real(self, i, data, names)
        return bytes([marker[0] ^ 1]) + marker[1:] if i == 2 else marker

    monkeypatch.setattr(ChunkStore, "write_chunk", corrupting)
    with pytest.raises(StoreDamaged) as e:
        run_sweep(cfg)
    msg = e.value.strerror
    assert isinstance(e.value, OSError) and "\n" not in msg
    assert msg.startswith("store: chunk 2 (trajectories 16..23)") and "again after recomputing" in msg


def test_damaged_chunk_on_a_full_disk_stops_naming_it_and_resumes(cfg, reference, copy, monkeypatch):
    os.remove(chunk_file(copy, "hitting_time", 1))
    real = ChunkStore.write_chunk

    def full(self, i, data, names=None):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(ChunkStore, "write_chunk", full)
    with pytest.raises(OSError) as e:
        run_sweep(cfg, store=copy)
    assert e.value.errno == errno.ENOSPC and "\n" not in e.value.strerror
    assert (
        "disk full while writing chunk 1" in e.value.strerror
        and "2 of 3 chunks are complete" in e.value.strerror
    )
    store = ChunkStore.attach(copy)
    assert store.done().tolist() == [True, False, True]  # the damaged chunk is pending again
    assert store.check([0, 2]) == {}
    monkeypatch.setattr(ChunkStore, "write_chunk", real)
    assert_same(run_sweep(cfg, store=copy), reference)


def test_damaged_array_metadata_stops_with_one_line(cfg, config_path, copy, tmp_path, env):
    # a garbled status/zarr.json cannot be healed chunk by chunk: before, it crashed with whatever
    # zarr raised; now StoreDamaged (an OSError) names the array, and the CLI exits 1 with one line
    with open(os.path.join(copy, "status", "zarr.json"), "w") as f:
        f.write('{"zarr_format": 3, "node_type": "array", "shape": [')
    with pytest.raises(StoreDamaged, match=r"array 'status'.*--overwrite"):
        run_sweep(cfg, store=copy)
    r = subprocess.run(
        [sys.executable, "-m", "rsjax", "sweep", str(config_path), "--store", copy, "--quiet"],
        env=env,
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 1, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "array 'status'" in r.stderr, r.stderr
    assert not os.path.exists(copy + ".lock")


# --------------------------------------------------------------------------- two writers

HOLD = """
import sys
from rsjax._sweep._store import ChunkStore
s = ChunkStore.open(sys.argv[1], config_hash=sys.argv[2], n_total=24, chunk_size=8, attrs={})
print("locked", flush=True)
sys.stdin.read()
"""


def test_overwrite_of_a_busy_store_is_refused_naming_the_holder(cfg, reference, copy, env):
    # before: --overwrite deleted the store under a running sweep, which then wrote an output
    # missing chunks (issue 16 item 1)
    key = ChunkStore.attach(copy).config_hash
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLD, copy, key],
        env=env,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        for overwrite in (True, False):
            with pytest.raises(StoreBusy) as e:
                run_sweep(cfg, store=copy, overwrite=overwrite)
            msg = str(e.value)
            assert isinstance(e.value, ValueError) and msg.startswith("store: ") and "\n" not in msg
            assert f"PID {holder.pid} on {HOST}" in msg
            assert ("--overwrite cannot discard" in msg) == overwrite
        assert ChunkStore.attach(copy).check() == {}, "the refused runs must not touch the store"
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
        holder.stdout.close()
        holder.stdin.close()
    # the kernel dropped the dead holder's lock: its lock file, still there, is no obstacle
    assert json.load(open(copy + ".lock"))["pid"] == holder.pid
    assert_same(run_sweep(cfg, store=copy, overwrite=True), reference)
    assert not os.path.exists(copy + ".lock")


CREATE = """
import os, sys, time
from rsjax._sweep import _store
from rsjax._sweep._store import ChunkStore, StoreBusy
slow = _store.ChunkStore._create_arrays
def slow_create(group, meta):     # a slow file system: creation takes a while
    time.sleep(0.5)
    slow(group, meta)
_store.ChunkStore._create_arrays = staticmethod(slow_create)
open(sys.argv[3] + ".ready-" + sys.argv[4], "w").close()
while not os.path.exists(sys.argv[3]):     # both start together, past their imports
    time.sleep(0.001)
try:
    s = ChunkStore.open(sys.argv[1], config_hash=sys.argv[2], n_total=24, chunk_size=8, attrs={})
except StoreBusy as e:
    print("busy", e)
else:
    print("opened")
    s.close()
"""


def test_two_sweeps_creating_one_store_at_once_never_break_it(cfg, reference, tmp_path, env):
    # before: each deleted the other's PATH.creating-* as stale, and one died or left a broken store
    from rsjax._params import steps_per_period
    from rsjax._sweep import config_hash, initial_conditions

    path = str(tmp_path / "new.chunks.zarr")
    key = config_hash(cfg, initial_conditions(cfg["initial_conditions"]), steps_per_period(6.0, 0.05))
    go = str(tmp_path.parent / f"{tmp_path.name}.go")
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", CREATE, path, key, go, str(k)],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for k in range(2)
    ]
    deadline = time.monotonic() + 60
    while not all(os.path.exists(f"{go}.ready-{k}") for k in range(2)):
        assert all(p.poll() is None for p in procs) and time.monotonic() < deadline
        time.sleep(0.005)
    open(go, "w").close()
    results = [p.communicate(timeout=120) for p in procs]
    for p, (_out, err) in zip(procs, results):
        assert p.returncode == 0, err
    outcomes = sorted(out.split()[0] for out, _ in results)
    assert outcomes in (["busy", "opened"], ["opened", "opened"]), results
    assert os.listdir(tmp_path) == ["new.chunks.zarr"], "no temporary or lock left behind"
    ChunkStore.attach(path)._validate()
    assert_same(run_sweep(cfg, store=path), reference)


def dead_pid():
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_temporaries_of_dead_processes_are_cleaned(cfg, copy, tmp_path):
    # before: .writing-PID directories were never removed, and a creation's temporary was removed
    # whoever owned it
    out = tmp_path / "o" / "sweep.nc"
    out.parent.mkdir()
    dead, alive = dead_pid(), os.getppid()
    stale = [
        f"{copy}.creating-{HOST}-{dead}-0badc0de",
        f"{copy}.discarded-{HOST}-{dead}-0badc0de",
        str(out.parent / f".sweep.nc.writing-{dead}"),
        str(out.parent / f".sweep.nc.writing-{HOST}-{dead}"),
        str(out.parent / f".sweep.nc.writing-{HOST}-{dead}.old"),
    ]
    kept = [
        str(out.parent / f".sweep.nc.writing-{HOST}-{alive}"),
        str(out.parent / f".sweep.nc.writing-elsewhere-{dead}"),
    ]  # another host's: cannot tell
    for d in stale + kept:
        os.makedirs(os.path.join(d, "x"))
    run_sweep(cfg, store=copy, output=str(out))
    assert [d for d in stale if os.path.exists(d)] == []
    assert all(os.path.isdir(d) for d in kept)
    assert out.is_file()


def test_store_and_output_must_be_apart(cfg, tmp_path):
    # before: only the same path was refused, and an output inside the store (or a store inside a
    # .zarr output) was deleted with it
    for store, output in (("x.zarr", "x.zarr"), ("x.zarr/s.zarr", "x.zarr"), ("s.zarr", "s.zarr/x.nc")):
        with pytest.raises(ValueError, match="^store: "):
            run_sweep(cfg, store=str(tmp_path / store), output=str(tmp_path / output))
    assert list(tmp_path.rglob("zarr.json")) == [] and list(tmp_path.rglob("*.lock")) == []


def test_lock_without_flock_is_an_exclusive_file(tmp_path, monkeypatch):
    # Lustre without -o flock answers ENOSYS: the lock is then an O_EXCL file naming its holder
    import fcntl

    def no_flock(fd, op):
        raise OSError(errno.ENOSYS, "Function not implemented")

    monkeypatch.setattr(fcntl, "flock", no_flock)
    path = str(tmp_path / "s.zarr")
    kw = dict(config_hash="h", n_total=8, chunk_size=8, attrs={})
    s = ChunkStore.open(path, **kw)
    with pytest.raises(StoreBusy, match=f"PID {os.getpid()} on {HOST}"):
        ChunkStore.open(path, **kw, overwrite=True)
    s.close()
    assert not os.path.exists(path + ".lock")
    with open(path + ".lock", "w") as f:  # left by a holder that died
        json.dump({"pid": dead_pid(), "host": HOST, "since": "then"}, f)
    ChunkStore.open(path, **kw).close()
    with open(path + ".lock", "w") as f:  # a holder on another host: it cannot be told dead
        json.dump({"pid": 1, "host": "elsewhere", "since": "then"}, f)
    with pytest.raises(StoreBusy, match="PID 1 on elsewhere"):
        ChunkStore.open(path, **kw)


def test_a_worker_never_writes_into_a_store_made_again(tmp_path):
    path = str(tmp_path / "s.zarr")
    kw = dict(config_hash="h", n_total=8, chunk_size=8, attrs={})
    with ChunkStore.open(path, **kw) as first:
        old_id = first.store_id
    ChunkStore.open(path, **kw, overwrite=True).close()
    with pytest.raises(OSError) as e:
        ChunkStore.attach(path, old_id)
    assert e.value.errno == errno.ESTALE


# --------------------------------------------------------------------------- Dask


def test_dask_losing_its_only_worker_is_healed(cfg, reference, tmp_path, env, monkeypatch):
    # before: the scattered plan died with the worker, and the run aborted with
    # "FutureCancelledError ... already forgotten"
    flag = tmp_path / "kill-one-worker"
    flag.touch()
    monkeypatch.setenv("RSJAX_CACHE_DIR", env["RSJAX_CACHE_DIR"])
    with kill_hook.armed(flag):  # the cluster run_sweep makes carries the hook
        ds = run_sweep(cfg, store=str(tmp_path / "s.chunks.zarr"), executor="dask", workers=1)
    assert not flag.exists() and (tmp_path / "kill-one-worker.killed").exists(), "no worker was killed"
    assert_same(ds, reference)


def test_dask_cluster_gone_stops_with_one_line_and_a_rerun_resumes(cfg, reference, copy, env, monkeypatch):
    # the scheduler of a cluster given by its address goes away mid-run (here: its only worker is
    # killed on its first chunk and the cluster is closed): before, the run died with Dask's
    # FuturesCancelledError; now ChunkFailed says so in one line and keeps what is done
    import threading

    store = ChunkStore.attach(copy)
    store.unmark(1)
    store.unmark(2)
    flag = os.path.join(os.path.dirname(copy), "kill-one-worker")
    open(flag, "w").close()
    monkeypatch.setenv("RSJAX_CACHE_DIR", env["RSJAX_CACHE_DIR"])
    with kill_hook.armed(flag):
        cluster = local_cluster(1)

    def close_once_killed():
        deadline = time.monotonic() + 120
        while not os.path.exists(flag + ".killed") and time.monotonic() < deadline:
            time.sleep(0.005)
        cluster.close()

    killer = threading.Thread(target=close_once_killed, daemon=True)
    killer.start()
    try:
        with pytest.raises(ChunkFailed) as e:
            run_sweep(cfg, store=copy, executor="dask", scheduler=cluster.scheduler_address)
    finally:
        killer.join(timeout=130)
        cluster.close()
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith("lost the Dask scheduler"), msg
    assert "1 of 3 chunks are complete" in msg and "rerun" in msg, msg
    lines = []
    assert_same(run_sweep(cfg, store=copy, log=lines.append), reference)
    assert "1 of 3 chunks already done" in " ".join(lines)


# --------------------------------------------------------------------------- plan


@pytest.fixture
def ram(monkeypatch):
    """This machine's memory, as the plan sees it."""

    def set_ram(nbytes, available=None):
        monkeypatch.setattr(_checks, "physical_memory", lambda: nbytes)
        monkeypatch.setattr(_checks, "available_memory", lambda: nbytes if available is None else available)

    return set_ram


def big(cfg, **sections):
    return cfg.replace(**sections)


def test_plan_refuses_too_many_initial_conditions_before_any_work(cfg, tmp_path, ram):
    # before: 10^8 initial conditions were sampled (4 GB) and the sweep started
    ram(16 * GiB)
    huge = big(cfg, initial_conditions={"count": 10**8})
    t0 = time.perf_counter()
    with pytest.raises(
        ValueError, match=r"^initial_conditions\.count: .* GiB, more than half of this machine's 16 GiB"
    ):
        run_sweep(huge, store=str(tmp_path / "s.zarr"))
    assert time.perf_counter() - t0 < 2 and os.listdir(tmp_path) == []


def test_plan_streams_a_large_grid_and_refuses_one_that_cannot_fit(cfg, tmp_path, ram, monkeypatch):
    grid = {
        "k_u": {"start": 1.0, "stop": 9.0, "num": 100},
        "k_v": {"start": 1.0, "stop": 12.0, "num": 100},
        "M": {"start": 1.5, "stop": 3.0, "num": 100},
        "T": {"start": 4.0, "stop": 8.0, "num": 10},
    }
    large = big(cfg, grid=grid, initial_conditions={"count": 64}, run={"floquet": True, "chunk_size": 4096})
    ram(16 * GiB)
    plan = plan_sweep(large)
    assert plan["grid_points"] == 10**7 and plan["trajectories"] == 64 * 10**7 and plan["chunks"] == 156250
    assert plan["assembly"] == "streamed"
    per_trajectory = plan["trajectories"] * _plan.TRAJECTORY_BYTES
    # held whole, the per-trajectory arrays alone would need several times what the assembly holds
    assert plan["output_bytes"] > per_trajectory > 5 * plan["memory"]["assembly"]
    ram(4 * GiB)
    with pytest.raises(ValueError, match=r"^grid: .*10000000 grid points x 64 initial conditions"):
        run_sweep(large, store=str(tmp_path / "s.zarr"))
    ram(16 * GiB)
    with pytest.raises(ValueError, match=r"^chunk_size: .* GiB"):  # an engine batch too large
        run_sweep(large, store=str(tmp_path / "s.zarr"), chunk_size=10**8)
    monkeypatch.setattr(_plan, "_free_files", lambda path: 10**8)
    with pytest.raises(ValueError, match=r"^chunk_size: .* 640000000 files, more than the 100000000"):
        run_sweep(large, store=str(tmp_path / "s.zarr"), chunk_size=8)
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize(
    "run, key",
    [
        ({"dt": 1e-9, "tf": 1.0}, "run.dt"),
        ({"dt": 1e-4, "tf": 1e6}, "run.tf"),
        ({"tol": 1e-12, "tf": 1e6}, "run.tol"),
    ],
)
def test_plan_refuses_more_steps_than_the_int32_counters_hold(cfg, tmp_path, run, key):
    raw = cfg.to_dict()
    raw["run"].pop("dt")
    raw["run"].update(run)
    with pytest.raises(ValueError, match=rf"^{key}: .*2\^31 steps"):
        run_sweep(raw, store=str(tmp_path / "s.zarr"))
    assert os.listdir(tmp_path) == []


def test_plan_is_logged_and_a_large_assembly_streams(cfg, reference, copy, tmp_path, monkeypatch):
    # above EAGER_BYTES the per-trajectory arrays are Dask arrays read block by block through the
    # checksums, and the output is written from them; here every sweep counts as large
    import logging

    import dask.array as da
    import xarray as xr

    monkeypatch.setattr(_plan, "EAGER_BYTES", 0)
    monkeypatch.setattr(store_mod, "READ_TRAJECTORIES", 4)
    monkeypatch.setattr(_dataset, "READ_TRAJECTORIES", 4)
    reads = []
    real = ChunkStore.read

    def counted(self, lo=0, hi=None, names=None):
        out = real(self, lo, hi, names)
        reads.append(len(next(iter(out.values()))))
        return out

    monkeypatch.setattr(ChunkStore, "read", counted)
    records = []
    handler = logging.Handler(logging.DEBUG)
    handler.emit = records.append
    logger = logging.getLogger("rsjax")
    level = logger.level
    logger.setLevel(logging.DEBUG)
    logger.addHandler(handler)
    out = tmp_path / "sweep.nc"
    try:
        ds = run_sweep(cfg, store=copy, output=str(out))
    finally:
        logger.removeHandler(handler)
        logger.setLevel(level)
    assert any(
        r.getMessage().startswith(
            "plan: 4 grid points x 6 initial conditions = 24 trajectories in 3 chunks of 8"
        )
        for r in records
    )
    assert isinstance(ds["hitting_time"].data, da.Array)
    assert_same(ds, reference)
    assert reads and max(reads) <= 12, "the store is read in blocks of whole points, never whole"
    with xr.open_dataset(out) as back:
        assert_same(back.load(), reference)


# --------------------------------------------------------------------------- a store's identity (issue 24)


@pytest.fixture
def holder(copy, env):
    """Another live process holding the store ``copy`` (as a running sweep does)."""
    key = ChunkStore.attach(copy).config_hash
    p = subprocess.Popen(
        [sys.executable, "-c", HOLD, copy, key],
        env=env,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert p.stdout.readline().strip() == "locked"
        yield p
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait()
        p.stdout.close()
        p.stdin.close()


def test_every_alias_of_a_held_store_is_the_same_store(cfg, copy, holder, tmp_path, monkeypatch):
    # before: a symlink or a trailing slash was locked by its own name (``S/.lock`` inside the
    # store), so a second run resumed or discarded the store under the first, exit 0, wrong output
    link = str(tmp_path / "alias.zarr")
    os.symlink(copy, link)
    monkeypatch.chdir(tmp_path)
    for name in (link, copy + "/", link + "/", os.path.relpath(copy), "./" + os.path.basename(copy) + "//"):
        for overwrite in (False, True):
            with pytest.raises(StoreBusy, match=f"PID {holder.pid} on {HOST}") as e:
                run_sweep(cfg, store=name, overwrite=overwrite)
            assert "\n" not in str(e.value)
    assert ChunkStore.attach(copy).check() == {}, "the refused runs must not touch the store"
    assert not os.path.exists(os.path.join(copy, ".lock")) and os.path.islink(link)


def test_a_deleted_lock_file_lets_no_second_run_in(cfg, reference, copy, holder):
    # before: with STORE.lock deleted, a second run with another config and --overwrite took "the"
    # lock and discarded the store under the first (all runs exit 0, trajectories wrong)
    os.remove(copy + ".lock")
    other = cfg.replace(run={"eps": 0.06})
    for c, overwrite in ((other, True), (cfg, False), (cfg, True)):
        with pytest.raises(StoreBusy, match="holds a lock on the store directory") as e:
            run_sweep(c, store=copy, overwrite=overwrite)
        assert "\n" not in str(e.value)
    assert ChunkStore.attach(copy).check() == {}


def test_a_holder_whose_lock_file_vanishes_stops_before_its_next_commit(cfg, reference, copy, monkeypatch):
    store = ChunkStore.attach(copy)
    store.unmark(1)
    store.unmark(2)
    real = ChunkStore.write_chunk

    def lock_deleted(self, i, data, names=None):
        if i == 2 and os.path.exists(copy + ".lock"):
            os.remove(copy + ".lock")
        return real(self, i, data, names)

    monkeypatch.setattr(ChunkStore, "write_chunk", lock_deleted)
    with pytest.raises(OSError) as e:
        run_sweep(cfg, store=copy)
    msg = e.value.strerror
    assert e.value.errno == errno.ENOLCK and "\n" not in msg, msg
    assert (
        msg.startswith(f"store: the lock file {copy}.lock was removed")
        and "stopped while writing chunk 2" in msg
    )
    assert "2 of 3 chunks are complete" in msg and "rerun" in msg, msg
    monkeypatch.setattr(ChunkStore, "write_chunk", real)
    assert_same(run_sweep(cfg, store=copy), reference)


def test_a_foreign_chunk_with_a_valid_marker_is_recomputed(cfg, reference, copy, tmp_path):
    # before: chunk 1 and its done-marker copied from a store of another eps were accepted
    other = str(tmp_path / "other.chunks.zarr")
    run_sweep(cfg.replace(run={"eps": 0.06}), store=other)
    theirs = ChunkStore.attach(other).read(8, 16)
    ours = ChunkStore.attach(copy).read(8, 16)
    assert not np.array_equal(theirs["hitting_time"], ours["hitting_time"], equal_nan=True)
    for name in list(store_mod.VARIABLES) + ["done"]:  # an all-fill chunk has no file
        if os.path.exists(chunk_file(other, name, 1)):
            shutil.copyfile(chunk_file(other, name, 1), chunk_file(copy, name, 1))
        elif os.path.exists(chunk_file(copy, name, 1)):
            os.remove(chunk_file(copy, name, 1))
    lines = []
    ds = run_sweep(cfg, store=copy, log=lines.append)
    assert healed_chunks(lines) == [1], lines
    assert any("copied from another store or config" in line for line in lines)
    assert_same(ds, reference)


@pytest.mark.parametrize("after", [0.3, 1.0, 2.5, "store"])
def test_ctrl_c_at_any_moment_is_130_one_line_and_resumes_bit_identical(
    cfg, reference, config_path, tmp_path, env, after
):
    # before: a Ctrl-C in the first seconds was swallowed ("Exception ignored in: _xla_gc_callback")
    # and the sweep ran on to exit 0, or ended in a traceback from inside ``import rsjax``;
    # "store": as soon as the store exists (the run is compiling or computing its chunks)
    store = tmp_path / "out" / "sweep.chunks.zarr"
    p = subprocess.Popen(
        [sys.executable, "-m", "rsjax", "sweep", str(config_path), "--quiet"],
        env=env,
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    if after == "store":
        deadline = time.monotonic() + 60
        while not store.exists() and p.poll() is None and time.monotonic() < deadline:
            time.sleep(0.002)
        assert store.exists() and p.poll() is None, "the run ended before its store was there"
    else:
        time.sleep(after)
    p.send_signal(signal.SIGINT)
    _out, err = p.communicate(timeout=60)
    assert p.returncode == 130, (p.returncode, err)
    assert err.splitlines() == [
        (
            "rsjax sweep: interrupted; the finished chunks are kept in the store, and a "
            "rerun of the same command resumes from them"
        )
    ], err
    assert not (tmp_path / "out" / "sweep.nc").exists()
    if store.exists():
        assert_same(run_sweep(cfg, store=str(store)), reference)


# ---- plans that count every byte (issue 24) -------------------------------------------------


def fake_disk(monkeypatch, free, total=None):
    """shutil.disk_usage as a file system with ``free`` bytes free (of ``total``, default twice
    that) would answer."""
    total = 2 * free if total is None else total
    usage = shutil._ntuple_diskusage(total, total - free, free)
    monkeypatch.setattr(shutil, "disk_usage", lambda path: usage)


def test_plan_over_the_free_bytes_is_refused_before_any_work(cfg, tmp_path, monkeypatch):
    # before: bytes were not checked (a 39 GiB output and store planned on a disk with less free)
    fake_disk(monkeypatch, free=1024)
    out, store = str(tmp_path / "o" / "sweep.nc"), str(tmp_path / "s.chunks.zarr")
    # the larger of the two is named (here the store, its markers outweigh the summaries)
    with pytest.raises(
        ValueError,
        match=r"^store: the output .* and the chunk store .* need about "
        r".* on the file system of .*, which has 1 KiB free",
    ) as e:
        run_sweep(cfg, output=out, store=store)
    assert "\n" not in str(e.value)
    with pytest.raises(ValueError, match=r"^store: the chunk store \(uncompressed\) .* 1 KiB free"):
        run_sweep(cfg, store=store)
    assert list(tmp_path.rglob("*")) == [tmp_path / "o"]  # made by the writability check only
    fake_disk(monkeypatch, free=10**11)
    plan = plan_sweep(cfg, store=store, output=out)
    assert plan["output_bytes"] > 0 and plan["store_bytes"] > 0


def test_a_sweep_of_a_billion_trajectories_is_refused_on_bytes(cfg, tmp_path, ram, monkeypatch):
    # the 1000 x 1000 points x 1000 ICs: 39 GiB of output and 39 GiB of store on 76 GB
    ram(64 * GiB)
    fake_disk(monkeypatch, free=76 * 10**9, total=252 * 10**9)
    huge = big(
        cfg,
        grid={
            "k_u": {"start": 1.0, "stop": 9.0, "num": 1000},
            "k_v": {"start": 1.0, "stop": 9.0, "num": 1000},
            "T": 6.0,
        },
        initial_conditions={"count": 1000},
        run={"chunk_size": 4096},
    )
    t0 = time.perf_counter()
    with pytest.raises(ValueError, match=r"^output\.path: .*39\.2 GiB.*39\.2 GiB.* need about 78\.4 GiB"):
        run_sweep(huge, output=str(tmp_path / "o.nc"))
    assert time.perf_counter() - t0 < 5 and not (tmp_path / "o.chunks.zarr").exists()


def test_a_full_disk_while_writing_the_output_says_so(cfg, copy, tmp_path, monkeypatch):
    # netCDF reported a full disk as "Permission denied"
    from rsjax._sweep import _run

    def full(ds, path):
        fake_disk(monkeypatch, free=0)
        raise PermissionError(errno.EACCES, "Permission denied")

    monkeypatch.setattr(_run, "write", full)
    with pytest.raises(OSError) as e:
        run_sweep(cfg, store=copy, output=str(tmp_path / "o.nc"))
    msg = e.value.strerror
    assert "\n" not in msg and msg.startswith("output.path: writing") and "No space left on device" in msg, (
        msg
    )
    assert "all 3 chunks are complete" in msg


SIMULATE_REFUSALS = [  # (kwargs, the name first in the message): each refused at once, no allocation
    ({"tf": 1e6, "dt": 0.01, "options": rsjax.Options(store_every=1)}, "store_every"),
    ({"x0": np.broadcast_to(np.asarray(rsjax.PAPER_X0, float), (10**9, 5))}, "initial_state"),
]


@pytest.mark.parametrize("kw, name", SIMULATE_REFUSALS, ids=[n for _k, n in SIMULATE_REFUSALS])
def test_simulate_counts_every_padded_lane_and_refuses_at_once(ram, kw, name):
    # before: store_every ran on past 90 s (stored states allocated for every padded lane, the
    # estimate counting trajectories), pad_to and a broadcast batch ended in MemoryError
    ram(16 * GiB)
    kw = dict(kw)
    x0 = kw.pop("x0", rsjax.PAPER_X0)
    t0 = time.perf_counter()
    with pytest.raises(ValueError, match=rf"^{name}: .* GiB, more than half of this machine's 16 GiB") as e:
        rsjax.plan_simulation(x0, **kw)
    assert time.perf_counter() - t0 < 5 and "\n" not in str(e.value)


def test_stored_states_beyond_the_available_memory_are_refused_naming_store_every_and_tf(ram):
    # before: with half the RAM (12 GiB) above the estimate (11.2 GiB) but less of it free, the run
    # started and ended in a MemoryError for 763 MiB
    ram(24 * GiB, available=4 * GiB)
    t0 = time.perf_counter()
    with pytest.raises(ValueError) as e:
        rsjax.plan_simulation(rsjax.PAPER_X0, tf=1e6, options=rsjax.Options(store_every=1))
    msg = str(e.value)
    assert msg.startswith("store_every: 1 over tf=1e+06 s (100000000 stored states"), msg
    assert msg.endswith("more than the 4 GiB this machine has available now"), msg
    assert time.perf_counter() - t0 < 5 and "\n" not in msg
    ram(24 * GiB, available=20 * GiB)  # the same request where that much is free: planned
    assert rsjax.plan_simulation(rsjax.PAPER_X0, tf=1e6, options=rsjax.Options(store_every=1)).stored_states


def test_simulate_estimate_counts_the_stored_states_of_a_kernel_call(ram):
    ram(16 * GiB)
    one = rsjax.plan_simulation(rsjax.PAPER_X0, tf=2e4, dt=0.01, options=rsjax.Options(store_every=1))
    # the trajectory's stored states (three copies), and a kernel call's: every lane of it holds a
    # segment's states (rsjax._engine's fixed sizes)
    from rsjax import _engine

    call = _engine.size_of("fast", _engine.EngineConfig(store_every=1)) * one.devices
    slots = _engine.store_slots(_engine.EngineConfig(store_every=1))
    assert one.memory_bytes >= 8 * 5 * (3 * one.stored_states + call * slots)


def test_pad_to_is_deprecated_and_allocates_nothing(ram):
    """pad_to is deprecated and ignored: no batch is padded on the host (every call has the
    kernel's size), so a huge one costs nothing; the warning names it at the caller's line."""
    ram(16 * GiB)
    small = rsjax.plan_simulation(rsjax.PAPER_X0, tf=60.0)
    with pytest.warns(DeprecationWarning, match=r"^pad_to: deprecated and does nothing") as w:
        opts = rsjax.Options(pad_to=10**9)
    assert w[0].filename == __file__
    huge = rsjax.plan_simulation(rsjax.PAPER_X0, tf=60.0, options=opts)
    assert huge.memory_bytes == small.memory_bytes


BAD_INPUTS = [  # (call, the message's start): one line naming what was typed, before any work
    (lambda: rsjax.plan_simulation(rsjax.PAPER_X0, rsjax.params(T=1e300)), r"T: the period T=1e\+300 s"),
    (lambda: rsjax.plan_simulation(rsjax.PAPER_X0, tol=1e-300), r"tol: must be at least 1e-15 s"),
    (
        lambda: rsjax.plan_simulation(rsjax.PAPER_X0, rsjax.params(T=1e300), tol=1e-3),
        r"T: the period T=1e\+300 s",
    ),
    (lambda: rsjax.metric("hitting_time", T=6.0, tf=60.0, dt=0.0), r"dt: must be positive"),
    (lambda: rsjax.metric("hitting_time", T=float("nan"), tf=60.0, dt=0.01), r"T: must be positive"),
    (
        lambda: rsjax.plan_simulation(rsjax.PAPER_X0, dt=1e-9, tf=1),
        r"dt: the period T=6 s at a step of dt=1e-09",
    ),
    (lambda: rsjax.plan_simulation(rsjax.PAPER_X0, dt=1e-300, tf=1), r"dt: "),
    (lambda: rsjax.floquet(rsjax.params(), rtol=float("nan")), r"rtol: must be a number in \(0, 1\)"),
    (lambda: rsjax.settle_surface([0.05], [-1.0]), r"r_values: must be positive"),
]


@pytest.mark.parametrize("k", range(len(BAD_INPUTS)))
def test_bad_inputs_are_named_in_one_line(k):
    # before: OverflowError from JAX, int32 OverflowError, ZeroDivisionError, "cannot convert float
    # NaN to integer", rtol=nan accepted, settle_surface's radii checked after the Floquet rates
    call, start = BAD_INPUTS[k]
    with pytest.raises(ValueError, match="^" + start) as e:
        call()
    assert "\n" not in str(e.value)


def test_cli_bad_inputs_name_the_flag_as_typed(config_path, tmp_path, monkeypatch):
    from helpers import run_cli_here

    utf16 = tmp_path / "utf16.toml"
    utf16.write_bytes(config_path.read_text(encoding="utf-8").encode("utf-16"))
    blob = tmp_path / "blob.toml"
    blob.write_bytes(bytes(range(128, 256)))
    cases = [
        (["simulate", "--count", 100_000_000, "--tf", 30], "--count (count): 100000000 initial conditions"),
        (["simulate", "--dt", 1e-9, "--tf", 1], "--dt (dt): "),
        (["simulate", "--dt", 1e-300, "--tf", 1], "--dt (dt): "),
        (["settle", "--surface-r", -1], "--surface-r: must be positive"),
        (["tune", "--count", 4, "--held-out", -1], "--held-out (held_out): must be an integer >= 0"),
        (["sweep", utf16], f"config: '{utf16}' is not a UTF-8 text file"),
        (["sweep", blob], f"config: '{blob}' is not a UTF-8 text file"),
    ]
    monkeypatch.chdir(tmp_path)
    for argv, start in cases:
        t0 = time.perf_counter()
        r = run_cli_here(argv)
        assert r.returncode == 2 and r.stderr.count("\n") == 1, (argv, r.stderr)
        assert r.stderr.startswith(f"rsjax {argv[0]}: error: {start}"), (argv, r.stderr)
        assert r.compiles == [] and time.perf_counter() - t0 < 5, (argv, r.compiles)


def test_a_sweep_refusal_is_one_line_without_the_plan_line(cfg, config_path, copy, tmp_path, monkeypatch):
    # before: "sweep: N grid points x ..." was printed, then the error
    from helpers import run_cli_here

    other = str(tmp_path / "other.chunks.zarr")
    ChunkStore.open(other, config_hash="0" * 64, n_total=1, chunk_size=1, attrs={}).close()
    monkeypatch.chdir(tmp_path)
    for store in (other, other + "/"):
        r = run_cli_here(["sweep", config_path, "--store", store])
        assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
        assert r.stderr.startswith("rsjax sweep: error: config: differs from the one that made the store"), (
            r.stderr
        )
    fake_disk(monkeypatch, free=0)
    r = run_cli_here(["sweep", config_path, "--store", str(tmp_path / "new.chunks.zarr")])
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert r.stderr.startswith("rsjax sweep: error: --store (store): the output 'out/sweep.nc'"), r.stderr


def test_a_full_disk_at_the_start_names_the_store(cfg, tmp_path, monkeypatch):
    # before: "No space left on device", no path
    def full(group, meta):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(ChunkStore, "_create_arrays", staticmethod(full))
    path = str(tmp_path / "s.chunks.zarr")
    with pytest.raises(OSError) as e:
        run_sweep(cfg, store=path)
    assert e.value.errno == errno.ENOSPC
    assert e.value.strerror == f"store: creating {path!r} failed (No space left on device)"
    assert os.listdir(tmp_path) == [], "no temporary or lock left behind"


def test_a_full_disk_as_the_lock_is_taken_names_the_lock_file(cfg, tmp_path, monkeypatch):
    real = os.write

    def full(fd, data):
        if b'"token"' in data:  # the holder's name, written into the lock file
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(fd, data)

    monkeypatch.setattr(os, "write", full)
    path = str(tmp_path / "s.chunks.zarr")
    with pytest.raises(OSError) as e:
        run_sweep(cfg, store=path)
    assert e.value.strerror == f"store: cannot lock {path}.lock (No space left on device)"
    assert os.listdir(tmp_path) == []


SWALLOW = """
import os, signal, sys, time
sys.argv = ["rsjax", "sweep"]          # this process is the CLI, as rsjax._interrupt sees it
import rsjax
from rsjax import _interrupt
_interrupt.GRACE_S = 0.5
_interrupt.arm("sweep")
if sys.argv[-1] == "unraisable":       # a Ctrl-C raised inside a gc callback or a __del__
    class Dropped:
        def __del__(self):
            raise KeyboardInterrupt
    Dropped()
else:                                  # a KeyboardInterrupt that some code swallows
    try:
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(5)
    except KeyboardInterrupt:
        pass
time.sleep(5)
print("ran on")
"""


@pytest.mark.parametrize("how", ["unraisable", "swallowed"])
def test_a_ctrl_c_that_is_swallowed_still_ends_the_run(env, how):
    # before: "Exception ignored in: _xla_gc_callback ... KeyboardInterrupt", and the sweep ran on
    r = subprocess.run(
        [sys.executable, "-c", SWALLOW, how], env=env, capture_output=True, text=True, timeout=60, check=False
    )
    assert r.returncode == 130 and "ran on" not in r.stdout, (r.returncode, r.stdout, r.stderr)
    assert r.stderr.splitlines() == [
        (
            "rsjax sweep: interrupted; the finished chunks are kept in the store, "
            "and a rerun of the same command resumes from them"
        )
    ], r.stderr
