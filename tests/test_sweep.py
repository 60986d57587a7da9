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
    sol = rsjax.simulate(x0, rsjax.params(k_u=3.0, k_v=1.0, M=1.5, T=6.0), tf=300.0)
    pt = {"k_u": 3.0, "k_v": 1.0, "M": 1.5, "T": 6.0}
    np.testing.assert_allclose(ds["hitting_time"].sel(pt).values, sol.hitting_time, rtol=0, atol=1e-9)
    conv = sol.converged
    assert float(ds["converged_fraction"].sel(pt)) == pytest.approx(conv.mean())
    expect_max = sol.hitting_time.max() if conv.all() else np.inf
    assert float(ds["hitting_time_max"].sel(pt)) == pytest.approx(expect_max)
    rho = rsjax._floquet.floquet(rsjax.params(k_u=3.0, k_v=1.0, M=1.5, T=6.0)).spectral_radius
    assert float(ds["spectral_radius"].sel(pt)) == pytest.approx(float(rho), abs=1e-9)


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
])
def test_config_validation(raw, key):
    with pytest.raises(ValueError, match=key.replace(".", r"\.")):
        normalise(raw)


def test_unreadable_ic_file(tmp_path):
    cfg = normalise({"initial_conditions": {"kind": "file", "path": str(tmp_path / "missing.npy")}})
    with pytest.raises(ValueError, match="initial_conditions.path"):
        run_sweep(cfg)
