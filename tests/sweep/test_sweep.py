"""Sweeps: config validation, output dims/coords/attrs, and summaries against the per-IC values."""

import json

import numpy as np
import pytest
from helpers import run_cli_here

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
    for v in (
        "hitting_time_max",
        "hitting_time_mean",
        "converged_fraction",
        "spectral_radius",
        "peak_control",
    ):
        assert v in ds


def test_summaries_match_direct_simulation(ds):
    x0 = ds["initial_state"].values
    sol = rsjax.simulate(
        x0,
        rsjax.params(k_u=3.0, k_v=1.0, M=1.5, T=6.0),
        tf=300.0,
        options=rsjax.Options(near_miss_margin=0.005),
    )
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
    assert 0 < count.sum() < nm.size  # the margin flags some, not all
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


def test_uncertainty_per_point_and_at_the_best(ds):
    from rsjax._stats import order_statistic_ranks

    ht, conv = ds["hitting_time"].values, ds["status"].values == 1
    n = ds.sizes["ic"]
    mc = ds["hitting_time_max_converged"].values
    some = conv.any(axis=-1)
    np.testing.assert_array_equal(mc, np.where(some, np.where(conv, ht, -np.inf).max(axis=-1), np.nan))
    ex = ds["hitting_time_max_exceedance"].values
    all_conv = conv.all(axis=-1)
    assert all_conv.any()
    np.testing.assert_array_equal(ex[all_conv], 1 - 0.05 ** (1 / n))
    assert np.all(ex[~all_conv & some] > 1 - 0.05 ** (1 / n)) and np.isnan(ex[~some]).all()
    # the q0.9 order-statistic interval from the sorted hitting times (inf: censored at tf)
    srt = np.sort(np.where(conv, ht, np.inf), axis=-1)
    lo, hi = order_statistic_ranks(n, 0.9, 0.95)
    np.testing.assert_array_equal(ds["hitting_time_q90_low"].values, 0.0 if lo is None else srt[..., lo])
    np.testing.assert_array_equal(ds["hitting_time_q90_high"].values, np.inf if hi is None else srt[..., hi])
    assert np.all(ds["hitting_time_q90_low"].values <= ds["hitting_time_q90"].values)
    b = best_point(ds)
    assert b["exceedance"] == 1 - 0.05 ** (1 / n)
    json.dumps(b, allow_nan=False)


@pytest.mark.parametrize("runner_low, overlaps", [(80.0, True), (95.0, False)])
def test_best_point_says_whether_its_interval_overlaps_the_runner_up(runner_low, overlaps):
    import xarray as xr

    dims = ("k_u", "k_v", "M", "T")
    shape = (3, 1, 1, 1)

    def var(v):
        return (dims, np.asarray(v, float).reshape(shape))

    ds = xr.Dataset(
        {
            "hitting_time_max": var([100.0, 110.0, np.inf]),
            "peak_control_max": var([1.0, 1.0, 1.0]),
            "hitting_time_max_exceedance": var([0.1, 0.1, np.nan]),
            "hitting_time_q90": var([85.0, 100.0, np.inf]),
            "hitting_time_q90_low": var([70.0, runner_low, np.inf]),
            "hitting_time_q90_high": var([90.0, np.inf, np.inf]),
        },
        coords={"k_u": [1.0, 2.0, 3.0], "k_v": [4.0], "M": [1.5], "T": [6.0]},
    )
    b = best_point(ds)
    assert b["params"]["k_u"] == 1.0 and b["q90_interval"] == [70.0, 90.0]
    assert b["runner_up"]["params"]["k_u"] == 2.0 and b["runner_up"]["q90_interval"] == [runner_low, None]
    assert b["overlaps_runner_up"] is overlaps
    json.dumps(b, allow_nan=False)
    # no runner-up under a bound that leaves one point
    ds["peak_control_max"][1] = 5.0
    assert best_point(ds, peak_control_bound=2.0)["runner_up"] is None


def test_heatmap_marks_the_best_point_and_titles_the_run(ds, tmp_path, monkeypatch):
    """Three varying axes: for each pair, a grid of panels over the third (xarray facets), so every
    grid point is drawn; the best point is marked in the one panel that holds it, and the title
    gives eps, tf and the number of ICs."""
    import matplotlib.figure

    seen = []
    save = matplotlib.figure.Figure.savefig

    def spy(fig, path, *a, **k):
        title = fig._suptitle.get_text() if fig._suptitle else fig.axes[0].get_title()
        panels = [ax for ax in fig.axes if ax.get_label() != "<colorbar>" and ax.collections]
        seen.append(
            (
                title,
                [[ln.get_label() for ln in ax.lines] for ax in panels],
                sum(c.get_array().size for ax in panels for c in ax.collections),
            )
        )
        return save(fig, path, *a, **k)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", spy)
    from rsjax import plot_landscape

    varying = [k for k in ("k_u", "k_v", "M", "T") if ds.sizes[k] > 1]
    assert len(varying) == 3
    paths = plot_landscape(ds, str(tmp_path / "plots"))
    assert len(paths) == len(seen) == 3  # (k_u, k_v), (k_u, T), (k_v, T)
    n_points = int(np.prod([ds.sizes[k] for k in varying]))
    b = best_point(ds)
    for title, labels, cells in seen:
        assert "eps=0.05" in title and "tf=300 s" in title and f"{ds.sizes['ic']} ICs" in title
        assert cells == n_points  # every grid point, in some panel
        marked = [any(lab.startswith("best") for lab in labs) for labs in labels]
        assert sum(marked) == 1  # in the one panel that holds it
    assert b["found"]


@pytest.mark.parametrize(
    "raw, key",
    [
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
    ],
)
def test_config_validation(raw, key):
    with pytest.raises(ValueError, match=key.replace(".", r"\.")):
        normalise(raw)


def test_config_tol():
    run = normalise({"run": {"tol": 1e-3}})["run"]
    assert run["tol"] == 1e-3 and run["dt"] is None
    run = normalise({})["run"]
    assert "tol" not in run and run["dt"] == 0.01 and run["near_miss_margin"] == 1e-4


def test_cli_bad_tol_exits_2(tmp_path):
    for run, key in (
        ("tol = 0.0", "run.tol"),
        ("tol = 1e-3\ndt = 0.01", "run.tol"),
        ("near_miss_margin = 2.0", "run.near_miss_margin"),
    ):
        p = tmp_path / "c.toml"
        p.write_text(f"[run]\n{run}\n")
        r = run_cli_here(["sweep", str(p), "--quiet"])
        assert r.returncode == 2
        err = r.stderr.splitlines()
        assert len(err) == 1 and err[0].startswith(f"rsjax sweep: error: {key}:"), err
        assert r.compiles == [], f"compiled {r.compiles} before refusing"


def test_unreadable_ic_file(tmp_path):
    cfg = normalise({"initial_conditions": {"kind": "file", "path": str(tmp_path / "missing.npy")}})
    with pytest.raises(ValueError, match="initial_conditions.path"):
        run_sweep(cfg)
