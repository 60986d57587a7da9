"""Sweeps refused before any work (issues 16, 24): plans that count every byte of memory and disk,
the int32 step counters, and one-line refusals from the API and the CLI. The sweep: tests/sweep/
conftest.py."""

from __future__ import annotations

import errno
import os
import shutil
import time

import pytest
from helpers.faults import assert_same, chunk_file, flip, healed_chunks, swap, truncate  # noqa: F401

from rsjax._sweep import _dataset, _plan, plan_sweep, run_sweep
from rsjax._sweep import _store as store_mod
from rsjax._sweep._store import ChunkStore

GiB = 2**30

pytestmark = pytest.mark.usefixtures("shared_cache")  # tests/sweep/conftest.py


# --------------------------------------------------------------------------- plan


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
        # tol: the adaptive path has no step grid; even its longest step cannot cover this horizon
        ({"tol": 1e-3, "tf": 1e10}, "run.tol"),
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

    class Records(logging.Handler):
        def emit(self, record):
            records.append(record)

    handler = Records(logging.DEBUG)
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
    msg = str(e.value.strerror)
    assert "\n" not in msg and msg.startswith("output.path: writing") and "No space left on device" in msg, (
        msg
    )
    assert "all 3 chunks are complete" in msg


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


def test_a_sweep_checks_each_value_once_and_plans_once(cfg, config_path, tmp_path, monkeypatch):
    # before: run_sweep checked chunk_size and the config's tf, dt, T and tol again in its plan, and
    # `rsjax sweep` made the plan twice (plan_sweep, then run_sweep's own)
    import collections

    from helpers import run_cli_here

    from rsjax import _checks

    seen = collections.Counter()
    for fn in ("integer", "positive_scalar", "positive", "tolerance"):
        real = getattr(_checks, fn)

        def counted(name, *a, _f=fn, _real=real, **k):
            seen[_f, name] += 1
            return _real(name, *a, **k)

        monkeypatch.setattr(_checks, fn, counted)
    plans = []
    real_plan = _plan.make_plan
    monkeypatch.setattr(_plan, "make_plan", lambda *a, **k: plans.append(1) or real_plan(*a, **k))
    run_sweep(cfg, chunk_size=8)
    assert seen["integer", "chunk_size"] == 1 and len(plans) == 1, (seen, plans)
    assert not [k for k in seen if k[1].startswith(("run.", "grid."))], seen  # checked when read
    seen.clear()
    monkeypatch.chdir(tmp_path)
    r = run_cli_here(["sweep", config_path, "--quiet", "--chunk-size", 8, "--out", tmp_path / "s.nc"])
    assert r.returncode == 0, r.stderr
    assert len(plans) == 2 and seen["integer", "chunk_size"] == 1, (seen, plans)
