"""How results read in Python: every result's repr is short (under 15 lines) and says its shape,
counts and headline numbers; summary() is a dict that prints exactly the CLI's text for the same
run; progress= means a tqdm bar everywhere (tune included); rsjax.landscape() equals the
equivalent `rsjax sweep` TOML and leaves the working directory as it was; a shipped sweep can be
shrunk from the command line; an unknown flag gets a did-you-mean in its subcommand's usage."""

from __future__ import annotations

import json
import os
from typing import Any

import numpy as np
import pytest
import xarray as xr
from helpers import run_cli_here

import rsjax
import rsjax.cli

TF = 200.0


def _short(r, *words):
    text = repr(r)
    assert len(text.splitlines()) < 15, text
    assert text.startswith(f"<rsjax.{type(r).__name__} "), text
    for w in words:
        assert w in text, (w, text)
    html = r._repr_html_()
    assert html.startswith("<div>") and type(r).__name__ in html
    return text


def _cli_text(args):
    r = run_cli_here(args + ["-q"])
    assert r.returncode == 0, r.stderr
    return r.stdout.rstrip("\n")


@pytest.fixture(scope="module")
def product_run():
    p = rsjax.Params(*np.meshgrid([2.0, 3.0], [4.0], [1.5], [6.0], indexing="ij"), eps=0.05)
    x0 = np.array([rsjax.PAPER_X0, [0.1, 0.2, -0.3, 0.4, 0.5]])
    return rsjax.simulate(x0, p, tf=TF, product=True)


def test_solution_repr_summary_and_cli_text(product_run, tmp_path):
    sol = product_run
    text = _short(sol, "shape (2, 2, 1, 1, 1)", "4 trajectories", "varying k_u")
    s = sol.summary()
    assert isinstance(s, dict) and s["count"] == 4 and s["converged"] == int(sol.converged.sum())
    # every per-trajectory line names its point: the initial condition and the k_u it ran
    lines = [ln for ln in str(s).splitlines() if ln.startswith("  [")]
    assert [ln.split("]")[0] for ln in lines] == [
        "  [ic=0 k_u=2",
        "  [ic=0 k_u=3",
        "  [ic=1 k_u=2",
        "  [ic=1 k_u=3",
    ], lines
    assert "[ic=0 k_u=3] converged: 137.916" in text
    # the CLI prints the same text for the same run, and the counts once, not twice
    np.save(tmp_path / "x0.npy", np.asarray(sol.initial_state[:, 0, 0, 0, 0]))
    r = run_cli_here(["simulate", "--ics", tmp_path / "x0.npy", "--k-u", "2", "3", "--tf", TF])
    assert r.returncode == 0, r.stderr
    assert r.stdout.rstrip("\n") == str(s)
    assert "4 trajectories" not in r.stderr


def test_floquet_summary_is_the_cli_text_and_eps_is_the_default():
    f = rsjax.floquet()  # params default to the paper's, as in gradient, tune, settle
    _short(f, "rho=0.954797")
    assert str(f.summary()) == _cli_text(["floquet"])
    d = json.loads(run_cli_here(["floquet", "--json", "-q"]).stdout)
    assert d["params"]["eps"] == 0.05 and f.to_dict()["params"]["eps"] == 0.05


def test_settle_and_surface_summaries_are_the_cli_text():
    args: dict[str, Any] = dict(count=16, seed=1, tf=TF)
    s = rsjax.settle(0.05, 1.0, **args, options=rsjax.Options(records=False))
    _short(s, "eps=0.05 r=1", "16 draws", "T(eps=0.05, r=1) > 200 s")  # 9 of 16 not converged by tf
    assert str(s.summary()) == _cli_text(["settle", "--count", "16", "--seed", "1", "--tf", TF])
    assert s.summary()["T_estimate"] == s.T_estimate
    surf = rsjax.settle_surface(
        [0.05], [0.5, 1.0], count=8, tf=TF, progress=True, options=rsjax.Options(records=False)
    )
    _short(surf, "1 eps x 2 r", "rho 0.954797")
    assert str(surf.summary()) == _cli_text(
        ["settle", "--surface-eps", "0.05", "--surface-r", "0.5", "1", "--count", "8", "--tf", TF]
    )


def test_gradient_summary_is_the_cli_text():
    g = rsjax.gradient("hitting_time", tf=TF)
    _short(g, "hitting_time", "d/dM")
    assert str(g.summary()) == _cli_text(["grad", "--metric", "hitting_time", "--tf", TF])


# the training set, grid, verification and bound of tests/test_tune.py's short run: in its xdist
# group (conftest.SHARED), these runs find their programs compiled
TUNE_X0 = rsjax.sample_ics(8, 1.0, 0, "sphere")
TUNE_KW: dict[str, Any] = dict(horizon=60.0, dt=0.01, verify_tf=600.0, peak_control_bound="initial")


def test_tune_progress_true_is_a_bar_and_its_summary_the_cli_text(capsys):
    x0 = TUNE_X0
    kw: dict[str, Any] = dict(steps=2, held_out=None, **TUNE_KW)
    res = rsjax.tune(x0, progress=True, **kw)  # crashed: TypeError, 'bool' object is not callable
    assert "tune" in capsys.readouterr().err  # the tqdm bar, on stderr
    _short(res, "softmax_settling_surrogate", "2 steps", "initial:", "final:")
    seen = []
    rsjax.tune(x0, progress=lambda i, h: seen.append(i), **kw)  # a callable still works
    assert seen == [0, 1, 2]
    with pytest.raises(ValueError, match="progress"):
        rsjax.tune(x0, progress="yes", **kw)  # pyright: ignore[reportArgumentType]  (a wrong type)
    assert "worst hitting time (plain simulation, 8 training ICs)" in str(res.summary())


def test_tune_cli_text_is_the_summary(tmp_path):
    x0 = TUNE_X0
    np.save(tmp_path / "x0.npy", x0)
    res = rsjax.tune(x0, steps=1, **TUNE_KW)
    assert str(res.summary()) == _cli_text(
        [
            "tune",
            "--ics",
            tmp_path / "x0.npy",
            "--steps",
            "1",
            "--horizon",
            "60",
            "--dt",
            "0.01",
            "--tf",
            "600",
            "--peak-control-bound",
            "initial",
            "--held-out",
            "0",
        ]
    )


# ---- a landscape in one call ------------------------------------------------------------------

GRID_TOML = """
[grid]
k_u = {start = 1.0, stop = 9.0, num = 4, log = true}
k_v = [1.0, 2.0, 4.0, 8.0]
M = 1.5
T = 6.0
[initial_conditions]
kind = "sphere"
radius = 1.0
count = 64
seed = 0
[run]
eps = 0.05
tf = 600.0
[output]
path = "land.nc"
"""


def test_landscape_equals_the_sweep_toml_and_leaves_the_cwd_alone(tmp_path, monkeypatch):
    work = tmp_path / "cwd"
    work.mkdir()
    monkeypatch.chdir(work)
    land = rsjax.landscape(
        k_u=dict(start=1.0, stop=9.0, num=4, log=True),
        k_v=[1.0, 2.0, 4.0, 8.0],
        M=1.5,
        T=6.0,
        count=64,
        radius=1.0,
        eps=0.05,
        tf=600.0,
    )
    assert sorted(os.listdir(work)) == [], os.listdir(work)  # nothing written: in memory
    ds = land.dataset
    assert dict(ds.sizes)["ic"] == 64 and (ds.sizes["k_u"], ds.sizes["k_v"]) == (4, 4)
    _short(land, "4 x 4 x 1 x 1", "64 ICs", "best worst-case hitting time")
    assert land["hitting_time_max"].equals(ds["hitting_time_max"])

    cli = tmp_path / "cli"
    cli.mkdir()
    (cli / "grid.toml").write_text(GRID_TOML)
    monkeypatch.chdir(cli)
    r = run_cli_here(["sweep", "grid.toml", "-q"])
    assert r.returncode == 0, r.stderr
    with xr.open_dataset(cli / "land.nc") as ref:
        for name in (
            "hitting_time",
            "status",
            "hitting_time_max",
            "peak_control_max",
            "near_miss_count",
            "hitting_time_q90",
            "initial_state",
        ):
            np.testing.assert_array_equal(ds[name].values, ref[name].values, err_msg=name)
        for k in ("k_u", "k_v", "M", "T"):
            np.testing.assert_array_equal(ds[k].values, ref[k].values)
        assert rsjax.best_point(ref) == land.best and land.best["found"]
        # the CLI's text is the written landscape's summary (its own elapsed time aside, the same)
        assert r.stdout.splitlines() == ["wrote land.nc"] + rsjax.Landscape.from_dataset(ref).summary().lines
    strip = lambda lines: [ln.split(" s); ")[-1] for ln in lines]  # noqa: E731
    assert strip(r.stdout.splitlines()[1:]) == strip(land.summary().lines)


def test_sweep_count_and_set_shrink_a_shipped_sweep(tmp_path):
    shipped = os.path.join(os.path.dirname(__file__), "..", "sweeps", "kukv_plane.toml")
    r = run_cli_here(
        [
            "sweep",
            shipped,
            "--count",
            "4",
            "--set",
            "grid.k_u.num=2",
            "--set",
            "grid.k_v.num=2",
            "--set",
            "run.tf=100",
            "--out",
            tmp_path / "small.nc",
            "--json",
            "-q",
        ]
    )
    assert r.returncode == 0, r.stderr
    with xr.open_dataset(tmp_path / "small.nc") as ds:
        assert (ds.sizes["k_u"], ds.sizes["k_v"], ds.sizes["ic"]) == (2, 2, 4)
        assert json.loads(ds.attrs["config"])["run"]["tf"] == 100.0
    bad = run_cli_here(["sweep", shipped, "--set", "grid.M.num=4", "--dry-run"])
    assert bad.returncode == 2 and "grid.M.num" in bad.stderr, bad.stderr
    bad = run_cli_here(["sweep", shipped, "--set", "run.tff=4", "--dry-run"])
    assert bad.returncode == 2 and "run.tff: unknown key" in bad.stderr, bad.stderr


# ---- the CLI's small things -------------------------------------------------------------------


def test_unknown_flag_gets_did_you_mean_from_its_subcommand():
    r = run_cli_here(["settle", "--epss", "0.05"])
    assert r.returncode == 2
    assert r.stderr.startswith("rsjax settle: error: unrecognized arguments: --epss"), r.stderr
    assert "did you mean --eps?" in r.stderr and "(see rsjax settle --help)" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1  # one line, as for every bad input


def test_a_mistyped_subcommand_or_choice_gets_did_you_mean():
    r = run_cli_here(["simulat"])
    assert r.returncode == 2 and "invalid choice: 'simulat'" in r.stderr, r.stderr
    assert "(did you mean 'simulate'?)" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = run_cli_here(["settle", "--measure", "sphre"])
    assert r.returncode == 2 and "(did you mean 'sphere'?)" in r.stderr, r.stderr
    r = run_cli_here(["xyzzy"])  # nothing near: no guess
    assert r.returncode == 2 and "did you mean" not in r.stderr, r.stderr


def test_a_large_batch_counts_its_unlisted_trajectories_and_names_no_flag_in_python():
    x0 = rsjax.sample_ics(3000, 1.0, 0, "sphere")
    sol = rsjax.simulate(x0, tf=20.0, options=rsjax.Options(records=False))
    text = _short(sol, "3000 trajectories")
    shown = [ln for ln in text.splitlines() if ln.startswith("  [")]
    assert (
        text.splitlines()[-1]
        == f"  ... {3000 - len(shown)} more trajectories: every one in to_dict() and to_xarray()"
    )
    lines = sol.summary().lines
    assert lines[-1] == "  ... 2990 more trajectories: every one in to_dict() and to_xarray()"
    assert not any("--" in ln for ln in lines)  # Python's summary advises no CLI flag
    from rsjax.cli import _format

    assert _format.simulate(sol)[-1] == "  ... 2990 more trajectories: every one with --json or --out FILE"


def test_landscape_summary_rounds_its_gains():
    ds_best = {
        "found": True,
        "hitting_time_max": 300.0,
        "peak_control_max": 1.0,
        "params": {"k_u": 4.160167646103808, "k_v": 2.0, "M": 1.5, "T": 6.0},
    }
    from rsjax._summary import landscape_lines

    class _Ds:
        sizes = {"k_u": 2, "k_v": 1, "M": 1, "T": 1, "ic": 4}
        attrs = {}

    line = landscape_lines(_Ds(), ds_best)[0]
    assert "at k_u=4.16, k_v=2, M=1.5, T=6 (peak control 1.000)" in line, line
    assert "4.160167" not in line


def test_every_subcommand_help_has_a_description():
    from rsjax.cli._parser import _subcommands

    for name, sub in _subcommands(rsjax.cli.build_parser()).items():
        assert sub.description and len(sub.description) > 40, name
        r = run_cli_here([name, "--help"])
        assert sub.description.split()[0] in r.stdout, name


def test_landscape_writes_only_what_it_is_asked_to(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    # 2 x 2 gains, 4 ICs, 100 s: the shrunk shipped sweep's shapes above, so its programs serve here
    land = rsjax.landscape(k_u=[2.0, 3.0], k_v=[4.0, 5.0], count=4, tf=100.0, output="land.nc")
    assert sorted(os.listdir(tmp_path)) == ["land.nc"]  # no chunk store beside it
    with xr.open_dataset(tmp_path / "land.nc") as ds:
        np.testing.assert_array_equal(ds["hitting_time"].values, land.dataset["hitting_time"].values)
    # a store named: kept, to resume
    rsjax.landscape(k_u=[2.0, 3.0], k_v=[4.0, 5.0], count=4, tf=100.0, store="resume.zarr")
    assert sorted(os.listdir(tmp_path)) == ["land.nc", "resume.zarr"]
