"""Resumable, distributed sweeps: the chunk store, the local and Dask executors, and their failures.

One tiny sweep throughout: 2 x 2 grid points (k_u, T) x 8 initial conditions from a file, tf = 150,
dt = 0.05. The initial conditions are chosen so that every status occurs: some converge, some do not
within tf, one starts inside the eps-ball (converged at t = 0) and one starts at radius 1e100, where
the first step overflows (failed).
Every comparison is bit for bit (the bytes of every variable, NaNs included).

The subprocesses and the Dask workers share the test run's persistent compilation cache (conftest
sets RSJAX_CACHE_DIR, which they inherit).
"""

from __future__ import annotations

import errno
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import xarray as xr
from helpers import kill_hook, run_cli_here

import rsjax
from rsjax._ics import sample_ics
from rsjax._sweep import load_config, run_sweep
from rsjax._sweep._executors import local_cluster
from rsjax._sweep._store import ChunkStore, default_store_path

CFG = """
[grid]
k_u = [3.0, 9.0]
k_v = 4.0
M = 1.5
T = [4.0, 6.0]
[initial_conditions]
kind = "file"
path = "ics.npy"
[run]
tf = {tf}
dt = 0.05
floquet = false
[output]
path = "out/sweep.zarr"
"""
N_TRAJECTORIES = 32


@pytest.fixture(scope="module")
def env():
    """The environment of the CLI subprocesses: this one's, with the run's compilation cache
    (RSJAX_CACHE_DIR, set by conftest), which this process fills too, so that each engine shape
    compiles once in the run, not once per process."""
    return dict(os.environ)


def write_config(d, tf=150.0, tol=None):
    ics = np.concatenate(
        [
            sample_ics(5, 1.0, 0, "sphere"),
            sample_ics(1, 0.3, 1, "sphere"),
            [[0.01, 0.0, 0.0, 0.0, 0.0]],
            sample_ics(1, 1e100, 2, "sphere"),
        ]
    )
    np.save(d / "ics.npy", ics)
    text = CFG.format(tf=tf)
    if tol is not None:  # the step chosen per trajectory from tol instead of dt
        text = text.replace("dt = 0.05", f"tol = {tol}")
    (d / "cfg.toml").write_text(text)
    return d / "cfg.toml"


@pytest.fixture(scope="module")
def kill_flag(tmp_path_factory):
    """Create this file to arm the kill hook: the next Dask task to claim it kills its worker."""
    return tmp_path_factory.mktemp("hook") / "kill-one-worker"


@pytest.fixture(scope="module")
def cluster(kill_flag):
    """One LocalCluster of two spawned worker processes for the module (they start in seconds, and
    keep their compiled engine from one test to the next); the workers inherit the run's
    compilation cache and the kill hook from the environment they are spawned with."""
    with kill_hook.armed(kill_flag):
        c = local_cluster(2)
    yield c
    c.close()


@pytest.fixture(scope="module")
def config_path(tmp_path_factory):
    return write_config(tmp_path_factory.mktemp("cfg"))


@pytest.fixture(scope="module")
def reference(config_path):
    """The uninterrupted run: one chunk, in memory."""
    return run_sweep(load_config(str(config_path)), chunk_size=1000)


TOL = 0.05


@pytest.fixture(scope="module")
def tol_config_path(tmp_path_factory):
    return write_config(tmp_path_factory.mktemp("cfg_tol"), tol=TOL)


@pytest.fixture(scope="module")
def tol_reference(tol_config_path):
    """The same sweep with [run] tol instead of dt: one chunk, in memory."""
    return run_sweep(load_config(str(tol_config_path)), chunk_size=1000)


def assert_same_bits(a, b):
    assert sorted(a.variables) == sorted(b.variables)
    for name in a.variables:
        x, y = a[name].values, b[name].values
        assert x.dtype == y.dtype and x.shape == y.shape, name
        if x.dtype.kind == "f":
            assert x.tobytes() == y.tobytes(), name
        else:
            assert np.array_equal(x, y), name


# --------------------------------------------------------------------------- determinism


def test_sweep_every_status_and_failed_is_nan(reference):
    status, ht = reference["status"].values, reference["hitting_time"].values
    assert set(np.unique(status)) == {1, 2, 3}
    assert np.isnan(ht[status != 1]).all() and np.isfinite(ht[status == 1]).all()
    assert (reference["failed_fraction"].values == 1 / 8).all()
    assert reference.attrs["n_chunks"] == 1 and len(reference.attrs["config_hash"]) == 64


@pytest.mark.parametrize("chunk_size", [3, 16])
def test_sweep_same_bits_across_chunk_sizes(reference, config_path, chunk_size):
    # 3 and 16 mix grid points and initial conditions differently within a chunk, and run the engine
    # on other batch shapes than the reference's single chunk of 32
    ds = run_sweep(load_config(str(config_path)), chunk_size=chunk_size)
    assert ds.attrs["n_chunks"] == -(-32 // chunk_size)
    assert_same_bits(ds, reference)


def test_sweep_config_hash_ignores_what_changes_no_number(config_path, tol_config_path):
    from rsjax._params import steps_per_period
    from rsjax._sweep import config_hash, initial_conditions

    cfg = load_config(str(config_path))
    x0 = initial_conditions(cfg["initial_conditions"])
    h = config_hash(cfg, x0, steps_per_period(6.0, 0.05))
    other = dict(
        cfg,
        output={"path": "elsewhere.nc"},
        run=dict(cfg["run"], chunk_size=7, peak_control_bound=2.0, floquet=True),
    )
    assert config_hash(other, x0, steps_per_period(6.0, 0.05)) == h
    assert config_hash(dict(cfg, run=dict(cfg["run"], tf=151.0)), x0, 120) != h
    assert config_hash(cfg, x0 * (1 + 1e-16 + 1e-15), 120) != h
    # the near-miss margin changes the stored flags; tol (in place of dt) changes every number
    assert config_hash(dict(cfg, run=dict(cfg["run"], near_miss_margin=1e-3)), x0, 120) != h
    tcfg = load_config(str(tol_config_path))
    assert tcfg["run"]["tol"] == TOL and tcfg["run"]["dt"] is None
    ht = config_hash(tcfg, x0, None)
    assert ht not in (h, config_hash(dict(tcfg, run=dict(tcfg["run"], tol=TOL / 2)), x0, None))


# --------------------------------------------------------------------------- resume


def test_sweep_near_miss_and_margins_stored(reference, config_path):
    # the chunk store carries near_miss and both margins, and the output has them per trajectory,
    # as simulate gives them for the same lanes (the sweep's Options: share_params=False)
    for name, kind in (("near_miss", "b"), ("entry_margin", "f"), ("prior_margin", "f")):
        assert reference[name].dims == ("k_u", "k_v", "M", "T", "ic") and reference[name].dtype.kind == kind
    x0 = np.load(config_path.parent / "ics.npy")
    sol = rsjax.simulate(
        x0,
        rsjax.params(k_u=9.0, T=4.0),
        tf=150.0,
        dt=0.05,
        options=rsjax.Options(steps_per_period=120, share_params=False),
    )
    pt = reference.sel(k_u=9.0, k_v=4.0, M=1.5, T=4.0)
    np.testing.assert_array_equal(pt["near_miss"].values, sol.near_miss)
    np.testing.assert_array_equal(pt["entry_margin"].values, sol.entry_margin)
    np.testing.assert_array_equal(pt["prior_margin"].values, sol.prior_margin)
    st = reference["status"].values
    assert np.isnan(reference["entry_margin"].values[st != 1]).all()
    assert np.isfinite(reference["entry_margin"].values[st == 1]).all()
    np.testing.assert_array_equal(reference["near_miss_count"].values, reference["near_miss"].values.sum(-1))


@pytest.mark.parametrize("chunk_size", [3, 16])
def test_sweep_tol_same_bits_across_chunk_sizes(tol_reference, chunk_size, tol_config_path):
    # with tol every trajectory's step comes from tol and its own T, and its refinement from its
    # own runs, so the chunking changes no bit either
    ds = run_sweep(load_config(str(tol_config_path)), chunk_size=chunk_size)
    assert_same_bits(ds, tol_reference)


def test_sweep_tol_matches_simulate(tol_reference, reference, tol_config_path):
    ds = tol_reference
    assert ds.attrs["tol"] == TOL and "steps_per_period" not in ds.attrs
    assert "tol" not in reference.attrs and reference.attrs["steps_per_period"] == 120
    x0 = np.load(tol_config_path.parent / "ics.npy")
    opts = rsjax.Options(share_params=False)
    for ku, T in ((3.0, 4.0), (9.0, 6.0)):
        sol = rsjax.simulate(x0, rsjax.params(k_u=ku, T=T), tf=150.0, tol=TOL, options=opts)
        pt = ds.sel(k_u=ku, k_v=4.0, M=1.5, T=T)
        np.testing.assert_array_equal(pt["status"].values, sol.status)
        np.testing.assert_array_equal(pt["hitting_time"].values, sol.hitting_time)
        np.testing.assert_array_equal(pt["near_miss"].values, sol.near_miss)
        np.testing.assert_array_equal(pt["prior_margin"].values, sol.prior_margin)
    # another step than the dt = 0.05 sweep's: other bits, the same statuses, hitting times within tol
    np.testing.assert_array_equal(ds["status"].values, reference["status"].values)
    conv = (ds["status"].values == 1) & ~ds["near_miss"].values & ~reference["near_miss"].values
    a, b = ds["hitting_time"].values[conv], reference["hitting_time"].values[conv]
    assert not np.array_equal(a, b) and np.abs(a - b).max() < TOL


def test_sweep_kill_and_resume_on_dask_is_bit_identical(reference, config_path, env, cluster, tmp_path):
    # SIGKILL a local run once its first chunk is marked done; resume it through the CLI on a Dask
    # LocalCluster of two spawned worker processes: the result is the uninterrupted run's, bit for
    # bit, so resuming, chunking and the executor change nothing.
    out = tmp_path / "out.zarr"
    store = default_store_path(str(out))
    args = [config_path, "--out", out, "--chunk-size", 2]
    proc = subprocess.Popen(
        [sys.executable, "-m", "rsjax", "sweep", *map(str, args), "--quiet"],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stderr is not None
    marker = os.path.join(store, "done", "c")
    deadline = time.monotonic() + 120
    while not (os.path.isdir(marker) and os.listdir(marker)):
        assert proc.poll() is None, proc.stderr.read()
        assert time.monotonic() < deadline, "no chunk finished in 120 s"
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.stderr.read() == ""  # --quiet
    proc.stderr.close()
    n_chunks = N_TRAJECTORIES // 2
    n_done = int(ChunkStore.attach(store).done().sum())
    assert 1 <= n_done < n_chunks and not out.exists()

    # resumed by the CLI in this process (the Dask workers compute the chunks); not --quiet: the
    # resume note, the bar (trajectories/s) and where the output goes
    r = run_cli_here(["sweep", *args, "--executor", "dask", "--scheduler", cluster.scheduler_address])
    assert r.returncode == 0, r.stderr
    assert f"{n_done} of {n_chunks} chunks already done" in r.stderr
    assert "traj/s" in r.stderr and str(out) in r.stderr and cluster.scheduler_address in r.stderr
    with xr.open_zarr(out) as ds:
        assert_same_bits(ds.load(), reference)


def test_sweep_overwrite_replaces_a_store_of_another_config(config_path, tmp_path):
    store = str(tmp_path / "s.chunks.zarr")
    cfg = load_config(str(config_path))
    run_sweep(cfg, store=store, chunk_size=16)
    short = dict(cfg, run=dict(cfg["run"], tf=20.0))
    with pytest.raises(ValueError, match="^config: differs.*--overwrite"):
        run_sweep(short, store=store, chunk_size=16)
    ds = run_sweep(short, store=store, chunk_size=16, overwrite=True)
    assert np.isnan(ds["hitting_time"].values[ds["status"].values != 1]).all()
    assert ChunkStore.attach(store).config_hash == ds.attrs["config_hash"]


def test_sweep_disk_full_keeps_completed_chunks(reference, config_path, tmp_path, monkeypatch):
    store = str(tmp_path / "s.chunks.zarr")
    cfg = load_config(str(config_path))
    real = ChunkStore.write_chunk
    calls = []

    def full_on_third(self, i, data, names=None):
        calls.append(i)
        if len(calls) == 3:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(self, i, data, names)

    monkeypatch.setattr(ChunkStore, "write_chunk", full_on_third)
    with pytest.raises(OSError) as e:
        run_sweep(cfg, store=store, chunk_size=8)
    assert e.value.errno == errno.ENOSPC
    assert "disk full" in str(e.value) and "2 of 4 chunks are complete" in str(e.value)
    assert "rerun" in str(e.value) and store in str(e.value)
    assert ChunkStore.attach(store).done().tolist() == [True, True, False, False]
    monkeypatch.setattr(ChunkStore, "write_chunk", real)
    assert_same_bits(run_sweep(cfg, store=store, chunk_size=8), reference)


def test_sweep_store_never_records_a_failed_hitting_time(tmp_path):
    with ChunkStore.open(str(tmp_path / "s.zarr"), config_hash="h", n_total=3, chunk_size=3, attrs={}) as s:
        marker = s.write_chunk(
            0,
            {
                "hitting_time": np.array([1.0, 2.0, 3.0]),
                "status": np.array([1, 2, 3]),
                "peak_control": np.ones(3),
                "effort": np.ones(3),
                "near_miss": np.array([True, False, True]),
                "entry_margin": np.array([0.01, np.nan, np.nan]),
                "prior_margin": np.array([np.inf, 2e-5, np.inf]),
            },
        )
        assert not s.done().any()
        with pytest.raises(OSError, match="not marked done"):  # nothing unmarked is read
            s.read()
        s.mark_done(0, marker)
        assert s.done().all()
        back = s.read()
    ht = back["hitting_time"]
    assert ht[0] == 1.0 and np.isnan(ht[1:]).all()
    assert back["near_miss"].dtype == bool and back["near_miss"].tolist() == [True, False, True]
    assert back["prior_margin"].tolist() == [np.inf, 2e-5, np.inf]


def test_sweep_store_of_an_older_layout_is_refused(tmp_path):
    # a store without the near-miss arrays (layout 1) cannot be resumed: it says so, not "config
    # differs", and --overwrite replaces it
    import json

    path = str(tmp_path / "old.chunks.zarr")
    ChunkStore.open(path, config_hash="h", n_total=2, chunk_size=2, attrs={}).close()
    meta = os.path.join(path, "zarr.json")
    with open(meta) as f:
        doc = json.load(f)
    doc["attributes"]["rsjax_sweep_store"] = 1
    with open(meta, "w") as f:
        json.dump(doc, f)
    with pytest.raises(ValueError, match="^store: .*another version of rsjax.*--overwrite"):
        ChunkStore.open(path, config_hash="h", n_total=2, chunk_size=2, attrs={})
    with ChunkStore.open(path, config_hash="h", n_total=2, chunk_size=2, attrs={}, overwrite=True) as s:
        assert "near_miss" in s.group and not s.done().any()


# --------------------------------------------------------------------------- Dask


def test_sweep_dask_worker_killed_mid_chunk_is_redone(reference, config_path, cluster, kill_flag, tmp_path):
    # The first task to claim the flag writes half a chunk of garbage and SIGKILLs its worker; Dask
    # reschedules the task, and the result is still the reference's, bit for bit.
    kill_flag.touch()
    ds = run_sweep(
        load_config(str(config_path)),
        store=str(tmp_path / "s.chunks.zarr"),
        chunk_size=4,
        executor="dask",
        scheduler=cluster.scheduler_address,
    )
    assert not kill_flag.exists(), "no task claimed the kill"
    pid = int((kill_flag.parent / (kill_flag.name + ".killed")).read_text())
    try:  # that worker process is gone (or a zombie not yet reaped)
        with open(f"/proc/{pid}/stat") as f:
            assert f.read().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        pass
    assert_same_bits(ds, reference)


# --------------------------------------------------------------------------- bad input


def test_sweep_bad_input_fails_at_the_start(config_path, tmp_path):
    cfg = load_config(str(config_path))
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    t0 = time.perf_counter()
    for kw, match in [
        ({"chunk_size": 0}, "^chunk_size:"),
        ({"chunk_size": 2.5}, "^chunk_size:"),
        ({"executor": "spark"}, "^executor:"),
        ({"workers": 2}, "^workers:"),
        ({"executor": "dask"}, "^store:"),
        ({"output": str(blocker / "out.nc")}, "^output: .*a-file/out.nc"),
        ({"store": str(blocker / "s.zarr")}, "^store: .*a-file/s.zarr"),
        ({"store": str(tmp_path)}, "^store: .*is not an rsjax sweep store"),
    ]:
        with pytest.raises(ValueError, match=match):
            run_sweep(cfg, **kw)
    assert time.perf_counter() - t0 < 5, "validation must come before any simulation"


def test_sweep_cli_bad_input_exits_2(config_path, tmp_path, monkeypatch):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    # a store made by another config (its hash differs): refused, naming the way out
    other = tmp_path / "other.chunks.zarr"
    ChunkStore.open(str(other), config_hash="0" * 64, n_total=1, chunk_size=1, attrs={}).close()
    cases = [
        ([config_path, "--store", other], f"config: differs from the one that made the store '{other}'"),
        ([config_path, "--chunk-size", 0], "--chunk-size"),
        ([config_path, "--executor", "spark"], "--executor"),
        ([config_path, "--out", blocker / "out.nc"], f"--out (out): '{blocker}/out.nc' is not writable"),
    ]
    monkeypatch.chdir(tmp_path)  # where a relative output path would be made
    for args, name in cases:
        r = run_cli_here(["sweep", *args, "--quiet"])
        assert r.returncode == 2, (args, r.stderr)
        assert len(r.stderr.splitlines()) == 1 and name in r.stderr, (args, r.stderr)
        assert "--overwrite" in r.stderr or "config: differs" not in r.stderr
        assert r.compiles == [], (args, f"compiled {r.compiles} before refusing")
    assert [p.name for p in tmp_path.rglob("*.chunks.zarr")] == [other.name]


def test_sweep_check_writable_uses_a_real_probe(tmp_path):
    from rsjax._checks import writable

    writable(str(tmp_path / "new" / "dir" / "x.nc"), "output.path")
    assert (tmp_path / "new" / "dir").is_dir() and not list((tmp_path / "new" / "dir").iterdir())
