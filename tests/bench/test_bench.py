"""rsjax bench (rsjax._bench): --list names every row, --only runs some with the rows their ratios
are to, and the C yardstick is the project's own rk4.c, built with the system's compiler (skipped
in one line where there is none). The workers' figures are not checked here (they are timings);
the rows' bookkeeping is, with the workers replaced where noted, and the C loop against rsjax."""

from __future__ import annotations

import importlib.util
import json

import numpy as np
import pytest
from helpers import run_cli_here

import rsjax
from rsjax._bench import _peers, _run, standard_case
from rsjax._bench._run import BASE, C_ROW, WORKERS, plan_rows, select


def test_list_names_every_row_in_the_order_the_bench_runs_them():
    r = run_cli_here(["bench", "--list", "--json"])
    assert r.returncode == 0, r.stderr
    rows = json.loads(r.stdout)["rows"]
    assert rows == [name for name, _ in plan_rows()]
    assert sorted(rows) == sorted(WORKERS)  # every worker has its row, and no row lacks a worker
    text = run_cli_here(["bench", "--list", "--quick"]).stdout.splitlines()
    assert [line.split()[0] for line in text] == rows and "rsjax-float64  N=1024" in text


@pytest.mark.parametrize(
    "only, want",
    [
        (["scipy-rk45"], [BASE, C_ROW, "scipy-rk45"]),
        ([BASE], [BASE, C_ROW]),
        (
            ["landscape-32x32-tol-1e-3", "rsjax-float32"],
            [BASE, "rsjax-float32", C_ROW, "landscape-32x32-tol-1e-3"],
        ),
    ],
)
def test_only_runs_its_rows_with_the_ones_their_ratios_are_to(only, want):
    assert [name for name, _ in select(plan_rows(), only)] == want


def test_no_peers_leaves_out_the_peers_and_keeps_the_c_yardstick():
    names = [name for name, _ in select(plan_rows(), peers=False)]
    assert C_ROW in names and BASE in names
    assert not set(names) & set(_run.PEERS) and len(names) == len(plan_rows()) - len(_run.PEERS)


@pytest.mark.parametrize("argv", [["--only", "rsjax-float65"], ["--only", ","], ["--yardstick", "no/such.c"]])
def test_bad_rows_and_a_missing_yardstick_exit_2_naming_the_flag(argv):
    r = run_cli_here(["bench", *argv])
    assert r.returncode == 2 and len(r.stderr.splitlines()) == 1, r.stderr
    assert r.stderr.startswith(f"rsjax bench: error: {argv[0]} ("), r.stderr
    assert "rsjax-float65" in r.stderr or "no row ''" in r.stderr or "no/such.c" in r.stderr


def _fake_spawn(seconds):
    """In place of the workers' subprocesses: a result with the given seconds per row."""

    def spawn(name, case, extra=None, timeout=3600):
        return dict(seconds=seconds[name], compile_s=0.0, hits=[1.0, None], peak_rss_mb=1.0)

    return spawn


def test_ratios_are_to_rsjax_float64_and_the_c_yardstick(monkeypatch):
    monkeypatch.setattr(_run, "_spawn", _fake_spawn({BASE: 2.0, C_ROW: 1.0, "rsjax-float32": 4.0}))
    monkeypatch.setattr(_run, "c_compiler", lambda: "/usr/bin/cc")
    report = _run.bench(quick=True, only=["rsjax-float32"])
    rows = {r["name"]: r for r in report["results"]}
    assert list(rows) == [BASE, "rsjax-float32", C_ROW] and "skipped" not in report
    assert rows[BASE]["ratio_to_c_yardstick"] == pytest.approx(0.5)
    assert rows["rsjax-float32"]["ratio_to_rsjax_float64"] == pytest.approx(0.5)
    assert rows["rsjax-float32"]["ratio_to_c_yardstick"] == pytest.approx(0.25)
    assert rows["rsjax-float32"]["max_abs_hit_diff_s"] == 0.0 and rows[C_ROW]["status_mismatches"] == 0


def test_the_public_simulate_row_times_itself_beside_the_engine_rows_call():
    # the worker itself, on a small case: the public call and the engine row's are the same
    # standard case (the same hitting times, to the bit), and both are the API's
    case = dict(standard_case(quick=True), n=32, tf=150.0)
    got = WORKERS["simulate-float64-no-records"](case, None)
    assert np.isfinite(got["hits"]).sum() >= 4
    assert got["same_hits_as_engine_row"] is True
    want = rsjax.simulate(rsjax.sample_ics(32, 1.0, 0, "sphere"), tf=150.0, dt=case["dt"]).hitting_time
    assert np.array_equal(got["hits"], want, equal_nan=True)


@pytest.mark.skipif(importlib.util.find_spec("numba") is None, reason="Numba is the bench extra")
@pytest.mark.skipif(_peers.c_compiler() is None, reason="no C compiler on this machine")
def test_the_numba_peer_hits_where_the_c_yardstick_does():
    # the same RK4 on the same grid, written as the C loop is (the reference once per stage for a
    # block of lanes, a lane frozen once inside): C's hits, but where rounding (Numba's fast-math,
    # not the own C build's) moves a crossing across a grid point, one step apart
    case = dict(standard_case(quick=True), n=70, tf=150.0)
    got = np.asarray(_peers._numba(case)["hits"])
    want = np.asarray(_peers._yardstick(case)["hits"])
    hit = np.isfinite(want)
    assert hit.sum() >= 8 and np.array_equal(np.isfinite(got), hit)
    assert np.all(np.abs(got[hit] - want[hit]) <= case["dt"] + 1e-9)
    assert np.mean(np.abs(got[hit] - want[hit]) < 1e-9) >= 0.9


def test_without_a_c_compiler_the_yardstick_is_skipped_in_one_line(monkeypatch):
    monkeypatch.setattr(_run, "_spawn", _fake_spawn({BASE: 2.0}))
    monkeypatch.setattr(_run, "c_compiler", lambda: None)
    said = []
    report = _run.bench(quick=True, only=[BASE], progress=said.append)
    assert [r["name"] for r in report["results"]] == [BASE]
    assert "ratio_to_c_yardstick" not in report["results"][0]
    assert list(report["skipped"]) == [C_ROW] and "no C compiler" in report["skipped"][C_ROW]
    assert [s for s in said if C_ROW in s] == [f"{C_ROW}: skipped, {report['skipped'][C_ROW]}"]


def test_the_c_compiler_is_cc_where_set(monkeypatch):
    monkeypatch.setenv("CC", "no-such-compiler-here")
    assert _peers.c_compiler() is None
    monkeypatch.setenv("CC", "")
    monkeypatch.setenv("PATH", "")
    assert _peers.c_compiler() is None
    with pytest.raises(RuntimeError, match="no C compiler"):
        _peers.build_c(str(_peers.OWN_C), _peers.OWN_FLAGS)


@pytest.mark.skipif(_peers.c_compiler() is None, reason="no C compiler on this machine")
def test_own_c_yardstick_hits_at_the_first_grid_point_inside():
    # RK4 on rsjax's grid and initial conditions: each hit is the first grid point at or after the
    # entry rsjax locates inside a step, so C's time is rsjax's rounded up to the grid (a dip that
    # starts and ends between two grid points aside: none among these lanes at this step)
    case = dict(standard_case(quick=True), n=32, tf=150.0)
    got = _peers._yardstick(case)
    want = rsjax.simulate(rsjax.sample_ics(32, 1.0, 0, "sphere"), tf=150.0, dt=case["dt"]).hitting_time
    assert got["nonfinite"] == 0 and got["threads"] >= 1 and got["seconds"] > 0
    assert np.array_equal(np.isfinite(got["hits"]), np.isfinite(want)) and np.isfinite(want).sum() >= 4
    late = got["hits"][np.isfinite(want)] - want[np.isfinite(want)]
    assert np.all((late >= -1e-9) & (late <= case["dt"] + 1e-9)), late


@pytest.mark.slow
def test_bench_only_prints_that_row_and_the_yardstick_in_one_run():
    r = run_cli_here(["bench", "--quick", "--only", BASE, "--json"])
    assert r.returncode == 0, r.stderr
    rows = {row["name"]: row for row in json.loads(r.stdout)["results"]}
    assert set(rows) == ({BASE, C_ROW} if _peers.c_compiler() else {BASE})
    assert all("error" not in row and row["traj_steps_per_s"] > 0 for row in rows.values())
