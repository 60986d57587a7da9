"""dt or tol, at every entry that takes both (issue 31): tol alone runs (no default dt is filled in
beside it), both together are refused naming them, in the API (ValueError) and the CLI (exit 2)."""

from __future__ import annotations

import inspect
import json
import os
from typing import Any

import numpy as np
import pytest
import xarray as xr
from helpers import run_cli_here

import rsjax

TOL = 1e-3
# a short horizon that still sees one of the four seeded draws converge (at about 156 s)
SMALL: dict[str, Any] = dict(count=4, tf=200.0)

# the public functions that take both dt and tol, each walked below with tol alone
WALKED = {"simulate", "settle", "settle_surface", "landscape", "plan_simulation", "adversarial_search"}


def test_every_public_function_with_dt_and_tol_is_walked():
    both = {
        name
        for name in rsjax.__all__
        if callable(obj := getattr(rsjax, name))
        and not inspect.isclass(obj)
        and {"dt", "tol"} <= set(inspect.signature(obj).parameters)
    }
    assert both == WALKED, both ^ WALKED


def test_landscape_at_a_tolerance_equals_the_sweep_toml_with_run_tol(tmp_path, monkeypatch):
    land = rsjax.landscape(k_u=[3.0], k_v=[4.0], tol=TOL, floquet=False, **SMALL)
    assert land.config is not None
    assert land.config["run"]["tol"] == TOL and land.config["run"]["dt"] is None
    ht = land.dataset["hitting_time"].values
    assert np.isfinite(ht).any()  # a real hitting time is compared below, not only NaNs
    (tmp_path / "tol.toml").write_text(
        "[grid]\nk_u = [3.0]\nk_v = [4.0]\n"
        '[initial_conditions]\nkind = "sphere"\ncount = 4\n'
        f'[run]\ntf = 200.0\ntol = {TOL}\nfloquet = false\n[output]\npath = "land.nc"\n'
    )
    monkeypatch.chdir(tmp_path)
    r = run_cli_here(["sweep", "tol.toml", "-q"])
    assert r.returncode == 0, r.stderr
    with xr.open_dataset(tmp_path / "land.nc") as ref:
        for name in ("hitting_time", "status", "near_miss", "hitting_time_max", "initial_state"):
            np.testing.assert_array_equal(land.dataset[name].values, ref[name].values, err_msg=name)
        assert json.loads(ref.attrs["config"])["run"]["tol"] == TOL
        # the written config reads back (it holds run.dt = None beside run.tol)
        read = rsjax.Landscape.from_dataset(ref).config
        assert read is not None and read["run"]["tol"] == TOL


def adversarial(dt=None, tol=None):
    """rsjax.adversarial_search over one generation of 8 draws (its dt is positional)."""
    opts = rsjax.Options(records=False)
    return rsjax.adversarial_search(8, 1.0, 0, rsjax.params(), 200.0, dt, opts, 1, tol=tol)


def test_api_entries_run_with_tol_alone_and_refuse_both():
    sol = rsjax.simulate(rsjax.PAPER_X0, tf=200.0, tol=TOL)
    assert sol.tol == TOL and np.isfinite(sol.hitting_time)
    assert rsjax.plan_simulation(rsjax.PAPER_X0, tf=200.0, tol=TOL).tol == TOL
    res = rsjax.settle(tol=TOL, verify=False, **SMALL)
    assert res.tol == TOL and res.T_estimate is not None
    surf = rsjax.settle_surface([0.05], [1.0], tol=TOL, **SMALL)
    assert np.isfinite(np.asarray(surf.to_xarray()["T_estimate"])).all()
    _, ts = adversarial(tol=TOL)
    assert ts.shape == (8,) and np.isfinite(ts).any()
    calls = {
        "simulate": lambda **kw: rsjax.simulate(rsjax.PAPER_X0, tf=200.0, **kw),
        "plan_simulation": lambda **kw: rsjax.plan_simulation(rsjax.PAPER_X0, tf=200.0, **kw),
        "settle": lambda **kw: rsjax.settle(verify=False, **SMALL, **kw),
        "settle_surface": lambda **kw: rsjax.settle_surface([0.05], [1.0], **SMALL, **kw),
        "landscape": lambda **kw: rsjax.landscape(k_u=[3.0], floquet=False, **SMALL, **kw),
        "adversarial_search": adversarial,
    }
    assert set(calls) == WALKED
    for name, call in calls.items():
        with pytest.raises(ValueError, match=r"dt.*tol|tol.*dt") as e:
            call(dt=0.01, tol=TOL)
        assert "not both" in str(e.value), name


@pytest.mark.parametrize(
    "argv",
    [
        ["simulate", "--tf", "200", "--tol", "1e-3"],
        ["settle", "--count", "4", "--tf", "200", "--tol", "1e-3"],
        ["settle", "--count", "4", "--tf", "200", "--tol", "1e-3", "--surface-eps", "0.05"],
    ],
    ids=["simulate", "settle", "settle-surface"],
)
def test_cli_commands_run_with_tol_alone_and_refuse_both(argv):
    r = run_cli_here([*argv, "--json", "-q"])
    assert r.returncode == 0, r.stderr
    both = run_cli_here([*argv, "--dt", "0.01"])
    assert both.returncode == 2 and "--dt" in both.stderr and "--tol" in both.stderr, both.stderr


def test_sweep_set_run_tol_replaces_a_shipped_configs_dt(tmp_path):
    shipped = os.path.join(os.path.dirname(__file__), "..", "sweeps", "kukv_plane.toml")
    shrink = ["--count", "4", "--set", "grid.k_u=[3.0]", "--set", "grid.k_v=[4.0]", "--set", "run.tf=200"]
    out = tmp_path / "tol.nc"
    r = run_cli_here(["sweep", shipped, *shrink, "--set", "run.tol=1e-3", "--out", out, "--json", "-q"])
    assert r.returncode == 0, r.stderr
    with xr.open_dataset(out) as ds:
        run = json.loads(ds.attrs["config"])["run"]
        assert run["tol"] == TOL and run["dt"] is None
    both = ["--set", "run.tol=1e-3", "--set", "run.dt=0.01"]
    both = run_cli_here(["sweep", shipped, *shrink, *both, "--dry-run"])
    assert both.returncode == 2 and "run.dt" in both.stderr and "run.tol" in both.stderr, both.stderr
