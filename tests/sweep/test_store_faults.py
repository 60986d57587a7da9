"""Faults injected into sweeps (issue 16, 24): damaged chunks, two writers on one store, Dask workers
and clusters lost, temporary files left by dead processes, a store's identity, and Ctrl-C at any
moment. The sweep, its store and its cache: tests/sweep/conftest.py. Every comparison is of every
variable's values, NaNs included (np.array_equal with equal_nan)."""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from typing import Any

import numpy as np
import pytest
from helpers import kill_hook
from helpers.faults import N_CHUNKS, assert_same, chunk_file, flip, healed_chunks, swap, truncate  # noqa: F401

from rsjax._sweep import _store as store_mod
from rsjax._sweep import run_sweep
from rsjax._sweep._executors import ChunkFailed, local_cluster
from rsjax._sweep._store import HOST, ChunkStore, StoreBusy, StoreDamaged

pytestmark = pytest.mark.usefixtures("shared_cache")  # tests/sweep/conftest.py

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
    msg = str(e.value.strerror)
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
    msg = str(e.value.strerror)
    assert e.value.errno == errno.ENOSPC and "\n" not in msg
    assert "disk full while writing chunk 1" in msg and "2 of 3 chunks are complete" in msg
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


@contextlib.contextmanager
def holding(store: str, env: dict):
    """A process that holds ``store``'s lock (HOLD) while the block runs, then is SIGKILLed."""
    key = ChunkStore.attach(store).config_hash
    p = subprocess.Popen(
        [sys.executable, "-c", HOLD, store, key],
        env=env,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert p.stdout is not None and p.stdin is not None
    try:
        assert p.stdout.readline().strip() == "locked"
        yield p
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait()
        p.stdout.close()
        p.stdin.close()


def test_overwrite_of_a_busy_store_is_refused_naming_the_holder(cfg, reference, copy, env):
    # before: --overwrite deleted the store under a running sweep, which then wrote an output
    # missing chunks (issue 16 item 1)
    with holding(copy, env) as holder:
        for overwrite in (True, False):
            with pytest.raises(StoreBusy) as e:
                run_sweep(cfg, store=copy, overwrite=overwrite)
            msg = str(e.value)
            assert isinstance(e.value, ValueError) and msg.startswith("store: ") and "\n" not in msg
            assert f"PID {holder.pid} on {HOST}" in msg
            assert ("--overwrite cannot discard" in msg) == overwrite
        assert ChunkStore.attach(copy).check() == {}, "the refused runs must not touch the store"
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
    kw: dict[str, Any] = dict(config_hash="h", n_total=8, chunk_size=8, attrs={})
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
    kw: dict[str, Any] = dict(config_hash="h", n_total=8, chunk_size=8, attrs={})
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


# --------------------------------------------------------------------------- a store's identity (issue 24)


@pytest.fixture
def holder(copy, env):
    """Another live process holding the store ``copy`` (as a running sweep does)."""
    with holding(copy, env) as p:
        yield p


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
    msg = str(e.value.strerror)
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
    # "store": as soon as the store exists (the run is compiling or computing its chunks).
    # A cold compilation cache of its own, so that the run is still going at every moment tried:
    # with the module's cache, warm from this process's runs, the whole sweep can end in under
    # 1 s on a quiet machine (exit 0 before the signal); cold it compiles for several seconds
    # after its store exists (whether or not rsjax keeps a cache by default: the folder is named)
    store = tmp_path / "out" / "sweep.chunks.zarr"
    cold = dict(env, RSJAX_CACHE_DIR=str(tmp_path / "cold_jax_cache"))
    p = subprocess.Popen(
        [sys.executable, "-m", "rsjax", "sweep", str(config_path), "--quiet"],
        env=cold,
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
        assert p.poll() is None, f"the run ended before the Ctrl-C at {after} s (status {p.returncode})"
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
