"""Sweeps: config validation, output dims/coords/attrs, and summaries against the per-IC values."""

import json

import numpy as np
import pytest

import rsjax
from rsjax._sweep import best_point, load_config, normalise, run_sweep, write

CFG = """
[grid]
k_u = [1.0, 3.0]
k_v = {start = 1.0, stop = 4.0, num = 2}
M = 1.5
T = [4.0, 6.0]
[initial_conditions]
kind = "sphere"
count = 6
seed = 3
[run]
tf = 300.0
floquet = true
near_miss_margin = 0.005   # wide, so that some trajectories are flagged and some are not
[output]
path = "out.nc"
"""


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    d = tmp_path_factory.mktemp("sweep")
    p = d / "c.toml"
    p.write_text(CFG)
    cfg = load_config(str(p))
    ds = run_sweep(cfg)
    write(ds, str(d / "out.nc"))
    return ds


def test_dims_coords_attrs(ds):
    assert ds["hitting_time"].dims == ("k_u", "k_v", "M", "T", "ic")
    assert ds["hitting_time"].shape == (2, 2, 1, 2, 6)
    assert list(ds["k_v"].values) == [1.0, 4.0]
    cfg = json.loads(ds.attrs["config"])
    assert cfg["initial_conditions"]["seed"] == 3 and ds.attrs["rsjax_version"] == rsjax.__version__
    for v in ("hitting_time_max", "hitting_time_mean", "converged_fraction", "spectral_radius", "peak_control"):
        assert v in ds


def test_summaries_match_direct_simulation(ds):
    x0 = ds["initial_state"].values
    sol = rsjax.simulate(x0, rsjax.params(k_u=3.0, k_v=1.0, M=1.5, T=6.0), tf=300.0,
                         options=rsjax.Options(near_miss_margin=0.005))
    pt = {"k_u": 3.0, "k_v": 1.0, "M": 1.5, "T": 6.0}
    np.testing.assert_allclose(ds["hitting_time"].sel(pt).values, sol.hitting_time, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(ds["near_miss"].sel(pt).values, sol.near_miss)
    np.testing.assert_allclose(ds["entry_margin"].sel(pt).values, sol.entry_margin, rtol=0, atol=1e-9)
    np.testing.assert_allclose(ds["prior_margin"].sel(pt).values, sol.prior_margin, rtol=0, atol=1e-9)
    assert int(ds["near_miss_count"].sel(pt)) == sol.summary()["near_miss"]
    conv = sol.converged
    assert float(ds["converged_fraction"].sel(pt)) == pytest.approx(conv.mean())
    expect_max = sol.hitting_time.max() if conv.all() else np.inf
    assert float(ds["hitting_time_max"].sel(pt)) == pytest.approx(expect_max)
    rho = rsjax._floquet.floquet(rsjax.params(k_u=3.0, k_v=1.0, M=1.5, T=6.0)).spectral_radius
    assert float(ds["spectral_radius"].sel(pt)) == pytest.approx(float(rho), abs=1e-9)


def test_near_miss_summaries(ds):
    nm = ds["near_miss"]
    assert nm.dims == ("k_u", "k_v", "M", "T", "ic") and nm.dtype == bool
    assert ds["entry_margin"].dims == ds["prior_margin"].dims == nm.dims
    assert ds["near_miss_count"].dims == ds["hitting_time_max_near_miss"].dims == ("k_u", "k_v", "M", "T")
    assert ds.attrs["near_miss_margin"] == 0.005
    count = ds["near_miss_count"].values
    np.testing.assert_array_equal(count, nm.values.sum(axis=-1))
    assert 0 < count.sum() < nm.size            # the margin flags some, not all
    # near_miss is the margins' verdict (no tol here)
    em = np.nan_to_num(ds["entry_margin"].values, nan=np.inf)
    np.testing.assert_array_equal(nm.values, (em < 0.005) | (ds["prior_margin"].values < 0.005))
    # the worst case's flag, point by point: the IC attaining the maximum where every IC converged,
    # a non-converged IC where the maximum is inf
    worst_nm = ds["hitting_time_max_near_miss"].values
    ht, st = ds["hitting_time"].values, ds["status"].values
    for idx in np.ndindex(count.shape):
        if (st[idx] == 1).all():
            want = bool(nm.values[idx][ht[idx] == ds["hitting_time_max"].values[idx]].any())
        else:
            want = bool(nm.values[idx][st[idx] != 1].any())
        assert worst_nm[idx] == want, idx
    b = best_point(ds)
    assert b["near_miss"] == bool(ds["hitting_time_max_near_miss"].sel(b["params"]))


def test_near_miss_survives_netcdf(ds, tmp_path):
    import xarray as xr

    write(ds, str(tmp_path / "o.nc"))
    with xr.open_dataset(tmp_path / "o.nc") as back:
        assert back["near_miss"].dtype == bool and back["hitting_time_max_near_miss"].dtype == bool
        np.testing.assert_array_equal(back["near_miss"].values, ds["near_miss"].values)
        np.testing.assert_array_equal(back["near_miss_count"].values, ds["near_miss_count"].values)
        assert np.array_equal(back["prior_margin"].values, ds["prior_margin"].values)


def test_best_point_respects_bound(ds):
    b = best_point(ds)
    worst = ds["hitting_time_max"].values
    assert b["hitting_time_max"] == pytest.approx(worst.min())
    tight = best_point(ds, peak_control_bound=float(ds["peak_control_max"].values.min()) - 1e-9)
    assert tight["found"] is False


@pytest.mark.parametrize("raw, key", [
    ({"grid": {"k_x": 1.0}}, "grid.k_x"),
    ({"gird": {}}, "gird"),
    ({"grid": {"k_u": []}}, "grid.k_u"),
    ({"grid": {"k_u": [1.0, -2.0]}}, "grid.k_u"),
    ({"grid": {"M": {"start": 1.0, "stop": 2.0}}}, "grid.M.num"),
    ({"run": {"dt": 0.0}}, "run.dt"),
    ({"run": {"tf": -1.0}}, "run.tf"),
    ({"initial_conditions": {"kind": "cube"}}, "initial_conditions.kind"),
    ({"initial_conditions": {"kind": "file"}}, "initial_conditions.path"),
    ({"output": {"path": "x.csv"}}, "output.path"),
    ({"run": {"chunk_size": 0}}, "run.chunk_size"),
    ({"run": {"chunk_size": 1.5}}, "run.chunk_size"),
    ({"run": {"tol": 0.0}}, "run.tol"),
    ({"run": {"tol": -1e-3}}, "run.tol"),
    ({"run": {"tol": float("nan")}}, "run.tol"),
    ({"run": {"tol": "1e-3"}}, "run.tol"),
    ({"run": {"tol": True}}, "run.tol"),
    ({"run": {"tol": [1e-3, 1e-2]}}, "run.tol"),
    ({"run": {"tol": 1e-3, "dt": 0.01}}, "run.tol"),
    ({"run": {"near_miss_margin": 1.0}}, "run.near_miss_margin"),
    ({"run": {"near_miss_margin": -1e-4}}, "run.near_miss_margin"),
])
def test_config_validation(raw, key):
    with pytest.raises(ValueError, match=key.replace(".", r"\.")):
        normalise(raw)


def test_config_tol():
    run = normalise({"run": {"tol": 1e-3}})["run"]
    assert run["tol"] == 1e-3 and run["dt"] is None
    run = normalise({})["run"]
    assert "tol" not in run and run["dt"] == 0.01 and run["near_miss_margin"] == 1e-4


def test_cli_bad_tol_exits_2(tmp_path, monkeypatch, capsys):
    import rsjax._runtime
    from rsjax import cli

    monkeypatch.setattr(rsjax._runtime, "enable_compilation_cache", lambda *a, **k: None)
    for run, key in (("tol = 0.0", "run.tol"), ("tol = 1e-3\ndt = 0.01", "run.tol"),
                     ("near_miss_margin = 2.0", "run.near_miss_margin")):
        p = tmp_path / "c.toml"
        p.write_text(f"[run]\n{run}\n")
        assert cli.main(["sweep", str(p), "--quiet"]) == 2
        err = capsys.readouterr().err.splitlines()
        assert len(err) == 1 and err[0].startswith(f"rsjax sweep: error: {key}:"), err


def test_unreadable_ic_file(tmp_path):
    cfg = normalise({"initial_conditions": {"kind": "file", "path": str(tmp_path / "missing.npy")}})
    with pytest.raises(ValueError, match="initial_conditions.path"):
        run_sweep(cfg)
