"""The ``rsjax`` command line, run as users run it: exit codes, stdout JSON and stderr are what is
checked.

The commands run in this process (rsjax.cli.main, through helpers.run_cli_here), which shares the
compiled engines with the API calls the results are compared against; one test runs ``python -m
rsjax`` and the installed ``rsjax`` script as real subprocesses, which find the engines in the test
run's compilation cache (RSJAX_CACHE_DIR, set by conftest).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import EPS, PAPER_HITTING_TIME, PAPER_RHO, run_cli_here

PAPER_X0 = ["0", "0", "0", "-1", "1"]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
BAD_INPUT_WALL_S = 20.0  # generous: validation must happen before any compilation

# The rows of the --ics files: the paper's point, a point already inside the eps-ball, and a point
# on the unit sphere that converges only after ~340 s (so neither by tf=10 nor by tf=200).
ICS = np.array([[0.0, 0.0, 0.0, -1.0, 1.0], [0.01, 0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, 1.0]])


# --------------------------------------------------------------------------- helpers


def _script() -> str:
    """The console script installed beside this interpreter."""
    exe = Path(sys.executable).parent / ("rsjax.exe" if os.name == "nt" else "rsjax")
    if not exe.exists():
        pytest.skip(f"console script not installed at {exe}")
    return str(exe)


def run_subprocess(args, *, script=False, timeout=300):
    """Run the installed CLI in a subprocess (it inherits the run's RSJAX_CACHE_DIR)."""
    cmd = ([_script()] if script else [sys.executable, "-m", "rsjax"]) + [str(a) for a in args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)


def run_json(args):
    r = run_cli_here(list(args) + ["--json"])
    assert r.returncode == 0, f"exit {r.returncode}\nstderr:\n{r.stderr}"
    assert "Traceback" not in r.stderr, r.stderr
    return json.loads(r.stdout)


def stderr_lines(proc):
    return [ln for ln in proc.stderr.splitlines() if ln.strip()]


# --------------------------------------------------------------------------- 1. help


@pytest.mark.parametrize("sub", [None, "paper", "simulate", "bench"])
def test_help(sub):
    args = ["--help"] if sub is None else [sub, "--help"]
    proc = run_cli_here(args)
    assert proc.returncode == 0, proc.stderr
    assert "usage:" in proc.stdout.lower()
    assert "rsjax" in proc.stdout
    if sub == "simulate":
        assert "--tol" in proc.stdout and "--near-miss-margin" in proc.stdout
    if sub is not None:
        assert sub in proc.stdout.splitlines()[0]
    else:
        for name in ("paper", "simulate", "bench"):
            assert name in proc.stdout
    assert "Traceback" not in proc.stderr


# --------------------------------------------------------------------------- 2. paper


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper_out")
    return run_json(["paper", "--plots", out]), out


def test_paper_hitting_time_and_status(paper_run):
    res, _ = paper_run
    assert isinstance(res["hitting_time"], float)
    assert abs(res["hitting_time"] - PAPER_HITTING_TIME) < 1e-3, res["hitting_time"]
    assert res["status"] == "converged"


def test_paper_final_state_on_eps_sphere(paper_run):
    res, _ = paper_run
    x = np.asarray(res["final_state"], dtype=float)
    assert x.shape == (5,)
    assert np.all(np.isfinite(x))
    # the regulator switches off on entering the eps-ball, so the state freezes on its boundary
    assert abs(np.linalg.norm(x) - EPS) < 1e-6, np.linalg.norm(x)
    assert abs(res["final_norm"] - np.linalg.norm(x)) < 1e-12


def test_paper_figures(paper_run):
    res, out = paper_run
    figs = res["figures"]
    assert isinstance(figs, list) and len(figs) == 4  # Figures 1-3 and |x^(t)| against eps
    assert len(set(figs)) == 4
    for f in figs:
        p = Path(f)
        assert p.is_file(), f
        assert p.resolve().parent == Path(out).resolve(), f"{f} not under --plots {out}"
        assert p.stat().st_size > 0
        with open(p, "rb") as fh:
            assert fh.read(8) == PNG_MAGIC, f"{f} is not a PNG"


# --------------------------------------------------------------------------- 3. simulate


def _check_per_ic_lists(d, n):
    for key in ("hitting_time", "status", "final_state", "peak_control"):
        assert isinstance(d[key], list), key
        assert len(d[key]) == n, key
    for st in d["status"]:
        assert st in ("converged", "not_converged", "failed")
    for x in d["final_state"]:
        assert len(x) == 5


@pytest.fixture(scope="module")
def x0_run():
    return run_json(["simulate", "--x0", *PAPER_X0, "--tf", "200"])


def test_simulate_x0(x0_run, paper_solution):
    d = x0_run
    _check_per_ic_lists(d, 1)
    assert d["status"] == ["converged"]
    t = d["hitting_time"][0]
    assert isinstance(t, float) and abs(t - PAPER_HITTING_TIME) < 1e-3, t
    assert abs(np.linalg.norm(d["final_state"][0]) - EPS) < 1e-6
    assert math.isfinite(d["peak_control"][0]) and d["peak_control"][0] > 0
    # the API's run of the same point (to 600 s: the trajectory up to the hit is the same)
    assert t == float(paper_solution.hitting_time)
    assert d["final_state"][0] == paper_solution.final_state.tolist()


@pytest.fixture(scope="module")
def ics_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("ics")
    npy, csv = d / "ics.npy", d / "ics.csv"
    np.save(npy, ICS)
    np.savetxt(csv, ICS, delimiter=",", fmt="%.17g")
    return npy, csv


@pytest.fixture(scope="module")
def ics_results(ics_files):
    npy, csv = ics_files
    return (
        run_json(["simulate", "--ics", npy, "--tf", "200"]),
        run_json(["simulate", "--ics", csv, "--tf", "200"]),
    )


def _check_ics_rows(d):
    _check_per_ic_lists(d, 3)
    # the paper's point
    assert d["status"][0] == "converged"
    assert abs(d["hitting_time"][0] - PAPER_HITTING_TIME) < 1e-3
    # inside the eps-ball from the start: converged at t = 0, state untouched
    assert d["status"][1] == "converged"
    assert d["hitting_time"][1] == 0.0
    assert np.allclose(d["final_state"][1], ICS[1], rtol=0, atol=1e-15)
    # the unit-sphere point: still outside at tf
    assert d["status"][2] == "not_converged"
    assert d["hitting_time"][2] is None
    assert np.linalg.norm(d["final_state"][2]) >= EPS


def test_simulate_ics_npy(ics_results):
    _check_ics_rows(ics_results[0])


def test_simulate_ics_csv(ics_results):
    _check_ics_rows(ics_results[1])


def test_simulate_ics_npy_equals_csv(ics_results):
    a, b = ics_results
    assert a == b


def test_simulate_ics_short_horizon(ics_files):
    """tf=10: the unit-sphere point and the paper's point have not converged; the eps-ball one has."""
    d = run_json(["simulate", "--ics", ics_files[1], "--tf", "10"])
    _check_per_ic_lists(d, 3)
    assert d["status"] == ["not_converged", "converged", "not_converged"]
    assert d["hitting_time"] == [None, 0.0, None]


def test_simulate_batch_row_matches_single(ics_results, x0_run):
    """The paper's point gives the same hitting time alone (--x0) as in a batch (--ics)."""
    assert abs(x0_run["hitting_time"][0] - ics_results[0]["hitting_time"][0]) < 1e-9


# --------------------------------------------------------------------------- near misses, --tol


@pytest.fixture(scope="module")
def api_ics():
    """rsjax.simulate on the --ics rows in this process, keyed by (tol, near-miss margin)."""
    import rsjax

    def sim(tol=None, margin=1e-4):
        return rsjax.simulate(ICS, tf=200.0, tol=tol, options=rsjax.Options(near_miss_margin=margin))

    return sim


def test_simulate_json_near_miss_and_margins(ics_results, api_ics):
    d, sol = ics_results[0], api_ics()
    assert isinstance(d["near_miss"], list) and len(d["near_miss"]) == 3
    assert all(isinstance(b, bool) for b in d["near_miss"])
    assert d["near_miss"] == sol.near_miss.tolist()
    assert d["summary"]["near_miss"] == sum(d["near_miss"])
    # entry margins where converged (null otherwise); prior margins null where none was measured
    assert [m is None for m in d["entry_margin"]] == [s != "converged" for s in d["status"]]
    np.testing.assert_allclose(np.array(d["entry_margin"], float), sol.entry_margin, rtol=1e-12)
    assert d["prior_margin"] == [float(m) if np.isfinite(m) else None for m in sol.prior_margin]
    assert d["config"]["near_miss_margin"] == 1e-4


def test_simulate_near_miss_margin_flag(ics_files, api_ics):
    # the paper's point passes within 0.9% of eps before it enters: a 1% margin flags it
    r = run_cli_here(
        ["simulate", "--ics", ics_files[0], "--tf", "200", "--near-miss-margin", "0.01", "--json"]
    )
    assert r.returncode == 0, r.stderr
    d, sol = json.loads(r.stdout), api_ics(margin=0.01)
    assert d["near_miss"] == sol.near_miss.tolist() and d["near_miss"][0] is True
    assert d["summary"]["near_miss"] == 1 and d["config"]["near_miss_margin"] == 0.01


def test_simulate_tol_json(ics_files, api_ics):
    r = run_cli_here(["simulate", "--ics", ics_files[0], "--tf", "200", "--tol", "1e-3", "--json"])
    assert r.returncode == 0, r.stderr
    d, sol = json.loads(r.stdout), api_ics(tol=1e-3)
    c = d["config"]
    assert c["tol"] == 1e-3 and c["steps_per_period"] is None
    assert c["dt"] == sol.config["dt"] and c["dt"] != 0.01 and c["dt_min"] <= c["dt"]
    assert d["status"] == ["converged", "converged", "not_converged"]
    assert d["hitting_time"][:2] == sol.hitting_time[:2].tolist()
    assert abs(d["hitting_time"][0] - PAPER_HITTING_TIME) < 1e-3
    assert d["near_miss"] == sol.near_miss.tolist()


def test_simulate_text_says_near_misses_and_dt(ics_files, api_ics):
    r = run_cli_here(
        ["simulate", "--ics", ics_files[0], "--tf", "200", "--tol", "1e-3", "--near-miss-margin", "0.01"]
    )
    assert r.returncode == 0, r.stderr
    sol = api_ics(tol=1e-3, margin=0.01)
    n = int(sol.near_miss.sum())
    assert n == 1
    lines = r.stdout.splitlines()
    assert f"{n} near misses (margin 0.01)" in lines[0]
    assert lines[1].startswith(f"step for tol 0.001 s: dt {sol.config['dt']:g} s")
    assert lines[3].endswith("(near miss)") and not lines[4].endswith("(near miss)")
    # without --tol there is no step line; the count is still there
    r = run_cli_here(["simulate", "--ics", ics_files[0], "--tf", "200"])
    assert "0 near misses (margin 0.0001)" in r.stdout and "step for tol" not in r.stdout


# --------------------------------------------------------------------------- 4-5. bad input


def _bad_files(d: Path):
    np.save(d / "shape34.npy", np.zeros((3, 4)))
    a = ICS.copy()
    a[1, 2] = np.nan
    np.save(d / "nan.npy", a)
    (d / "cell.csv").write_text("0,0,0,-1,1\n0,0,abc,0,0\n")
    np.save(d / "good.npy", ICS)
    (d / "empty.csv").write_text("")
    np.save(d / "empty.npy", np.zeros((0, 5)))
    np.save(d / "complex.npy", ICS + 1j)


# (id, argv after "rsjax" with {d} for the temp folder, flag the message must name or None)
BAD = [
    ("ics-empty-csv", ["simulate", "--ics", "{d}/empty.csv"], "--ics"),
    ("ics-empty-npy", ["simulate", "--ics", "{d}/empty.npy"], "--ics"),
    ("ku0", ["simulate", "--ku", "0"], "--ku"),
    ("ku-neg", ["simulate", "--ku", "-1"], "--ku"),
    ("kv0", ["simulate", "--kv", "0"], "--kv"),
    ("M-neg", ["simulate", "--M", "-2"], "--M"),
    ("T0", ["simulate", "--T", "0"], "--T"),
    ("eps0", ["simulate", "--eps", "0"], "--eps"),
    ("tf0", ["simulate", "--tf", "0"], "--tf"),
    ("dt0", ["simulate", "--dt", "0"], "--dt"),
    ("dt-neg", ["simulate", "--dt", "-0.1"], "--dt"),
    ("dt-not-small", ["simulate", "--dt", "1"], "--dt"),
    ("tol0", ["simulate", "--tol", "0"], "--tol"),
    ("tol-neg", ["simulate", "--tol", "-1e-3"], "--tol"),
    ("tol-nan", ["simulate", "--tol", "nan"], "--tol"),
    ("tol-word", ["simulate", "--tol", "fine"], "--tol"),
    ("tol-and-dt", ["simulate", "--tol", "1e-3", "--dt", "0.01"], "--tol"),
    ("dt-and-tol", ["simulate", "--dt", "0.01", "--tol", "1e-3"], "--tol"),
    ("near-miss-margin-1", ["simulate", "--near-miss-margin", "1"], "--near-miss-margin"),
    ("near-miss-margin-neg", ["simulate", "--near-miss-margin", "-1e-4"], "--near-miss-margin"),
    ("settle-tol0", ["settle", "--tol", "0"], "--tol"),
    ("settle-tol-and-dt", ["settle", "--tol", "1e-3", "--dt", "0.01"], "--tol"),
    ("settle-near-miss-margin", ["settle", "--near-miss-margin", "2"], "--near-miss-margin"),
    ("settle-measure", ["settle", "--measure", "cube"], "--measure"),
    ("settle-confidence", ["settle", "--confidence", "1.5"], "--confidence"),
    ("ku-nan", ["simulate", "--ku", "nan"], "--ku"),
    ("x0-nan", ["simulate", "--x0", "0", "0", "nan", "-1", "1"], "--x0"),
    ("x0-inf", ["simulate", "--x0", "0", "0", "inf", "-1", "1"], "--x0"),
    ("x0-four", ["simulate", "--x0", "0", "0", "0", "-1"], "--x0"),
    ("ics-missing", ["simulate", "--ics", "{d}/missing.npy"], "--ics"),
    ("ics-shape", ["simulate", "--ics", "{d}/shape34.npy"], "--ics"),
    ("ics-csv-cell", ["simulate", "--ics", "{d}/cell.csv"], "--ics"),
    ("ics-nan", ["simulate", "--ics", "{d}/nan.npy"], "--ics"),
    ("bogus-option", ["simulate", "--bogus"], "--bogus"),
    ("unknown-subcommand", ["frobnicate"], None),
    ("x0-and-ics", ["simulate", "--x0", *PAPER_X0, "--ics", "{d}/good.npy"], "--ics"),
    ("grad-metric", ["grad", "--metric", "speed"], "--metric"),
    ("grad-per-traj-batch", ["grad", "--metric", "cost", "--count", "3"], "--metric"),
    ("grad-x0-and-count", ["grad", "--metric", "cost", "--x0", *PAPER_X0, "--count", "3"], "--x0"),
    ("grad-count0", ["grad", "--metric", "max_cost", "--count", "0"], "--count"),
    ("grad-dt", ["grad", "--metric", "cost", "--dt", "1"], "--dt"),
    ("tune-no-ics", ["tune"], "--count"),
    ("tune-steps", ["tune", "--count", "2", "--steps", "-1"], "--steps"),
    ("tune-lr", ["tune", "--count", "2", "--lr", "0"], "--lr"),
    ("tune-bound", ["tune", "--count", "2", "--peak-control-bound", "paper"], "--peak-control-bound"),
    ("tune-metric", ["tune", "--count", "2", "--metric", "cost"], "--metric"),
    (
        "tune-landscape",
        ["tune", "--count", "2", "--plots", "{d}/o", "--landscape", "{d}/none.nc"],
        "--landscape",
    ),
    ("tune-landscape-no-out", ["tune", "--count", "2", "--landscape", "{d}/good.npy"], "--landscape"),
    ("ics-complex", ["simulate", "--ics", "{d}/complex.npy"], "--ics"),
    ("paper-plots-under-a-file", ["paper", "--plots", "{d}/good.npy/figures"], "--plots"),
]


@pytest.fixture(scope="module")
def bad_results(tmp_path_factory):
    d = tmp_path_factory.mktemp("bad")
    _bad_files(d)
    res = {}
    for cid, argv, _ in BAD:
        t0 = time.perf_counter()
        res[cid] = (run_cli_here([a.replace("{d}", str(d)) for a in argv]), time.perf_counter() - t0)
    return res


def _check_bad(proc, wall, flag):
    lines = stderr_lines(proc)
    assert proc.returncode == 2, f"exit {proc.returncode}, stderr:\n{proc.stderr}"
    assert "Traceback" not in proc.stderr, proc.stderr
    assert len(lines) == 1, f"expected one stderr line, got {len(lines)}:\n{proc.stderr}"
    assert "error" in lines[0]
    if flag is not None:
        assert flag in lines[0], f"{flag!r} not named in {lines[0]!r}"
    assert proc.stdout.strip() == "", proc.stdout
    assert wall < BAD_INPUT_WALL_S, f"took {wall:.1f} s: validation after compilation?"


@pytest.mark.parametrize("cid,flag", [(c[0], c[2]) for c in BAD], ids=[c[0] for c in BAD])
def test_bad_input(cid, flag, bad_results):
    proc, wall = bad_results[cid]
    _check_bad(proc, wall, flag)
    # refused before anything was compiled (in this process, where the counter sees every
    # compilation, persistent-cache loads included)
    assert proc.compiles == [], f"compiled {proc.compiles} before refusing"


# --------------------------------------------------------------------------- 6. grad and tune


def test_grad_json():
    d = run_json(["grad", "--metric", "spectral_radius", "--mode", "forward"])
    assert d["value"] == pytest.approx(PAPER_RHO, abs=5e-6)
    assert set(d["gradient"]) == {"k_u", "k_v", "M", "T"}
    assert all(isinstance(v, float) for v in d["gradient"].values())
    assert d["metric"] == "spectral_radius" and d["mode"] == "forward"


def test_grad_of_a_nan_metric_exits_1_without_a_gradient():
    r = run_cli_here(
        [
            "grad",
            "--metric",
            "max_hitting_time",
            "--r",
            "1",
            "--count",
            "3",
            "--tf",
            "60",
            "--mode",
            "forward",
            "--json",
        ]
    )
    assert r.returncode == 1, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "no gradient" in lines[0] and "of 3 trajectories" in lines[0]
    d = json.loads(r.stdout)
    assert f"--tf {d['suggestion']['tf']:g} should do" in lines[0] and "Traceback" not in r.stderr
    assert d["value"] is None and all(v is None for v in d["gradient"].values())
    assert d["suggestion"]["tf"] > 60


def test_settle_reports_citable_statistics():
    r = run_cli_here(
        ["settle", "--samples", "8", "--seed", "2", "--tf", "450", "--measure", "sphere", "--json"]
    )
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["measure"] == "sphere" and d["exceedance"]["samples"] == 8
    assert "ci_low" not in d["quantiles"]["1.0"] and d["quantiles"]["1.0"]["lower_bound"] is True
    if d["exceedance"]["draws_above"] == 0:
        assert d["exceedance"]["probability"] == 1 - 0.05 ** (1 / 8)
    assert d["worst_verified"] is True
    S = np.asarray(d["survival"]["S"])
    assert np.all(np.diff(S) <= 0) and np.all(np.asarray(d["survival"]["lo"]) <= S)
    text = run_cli_here(["settle", "--samples", "8", "--seed", "2", "--tf", "450", "--measure", "sphere"])
    assert text.returncode == 0 and "a lower bound" in text.stdout and "no interval" in text.stdout
    assert "uniform on the sphere" in text.stdout and "verified" in text.stdout


def test_tune_json():
    # 8 training ICs (seed 0) and 8 held out on tests/test_tune.py's grid: in its xdist group
    # (conftest.SHARED), the programs are compiled already
    d = run_json(
        [
            "tune",
            "--count",
            "8",
            "--steps",
            "1",
            "--held-out",
            "8",
            "--horizon",
            "60",
            "--dt",
            "0.01",
            "--peak-control-bound",
            "initial",
            "--tf",
            "600",
        ]
    )
    for key in (
        "initial",
        "final",
        "worst_hitting_time_initial",
        "worst_hitting_time_final",
        "peak_control_initial",
        "peak_control_final",
    ):
        assert key in d
    assert d["initial"] == {"k_u": 3.0, "k_v": 4.0, "M": 1.5, "T": 6.0}
    assert set(d["final"]) == {"k_u", "k_v", "M", "T"}
    assert d["held_out"]["count"] == 8


# --------------------------------------------------------------------------- 7. script == module


def test_module_and_script_run_as_programs(x0_run, jax_cache_dir):
    """`python -m rsjax` and the installed `rsjax` script, as subprocesses: the same JSON as the
    in-process run, and a bad input's exit status 2 with one line on stderr."""
    args = ["simulate", "--x0", *PAPER_X0, "--tf", "200", "--json"]
    via_module = run_subprocess(args)
    via_script = run_subprocess(args, script=True)
    for proc in (via_module, via_script):
        assert proc.returncode == 0, f"exit {proc.returncode}\nstderr:\n{proc.stderr}"
        assert "Traceback" not in proc.stderr, proc.stderr
    assert json.loads(via_module.stdout) == json.loads(via_script.stdout) == x0_run
    assert os.environ["RSJAX_CACHE_DIR"] == jax_cache_dir and os.listdir(jax_cache_dir)
    bad = run_subprocess(["simulate", "--ku", "0"], script=True)
    assert bad.returncode == 2 and bad.stdout == "", bad
    lines = stderr_lines(bad)
    assert len(lines) == 1 and lines[0].startswith("rsjax simulate: error: --ku"), bad.stderr


def test_one_default_horizon_everywhere():
    import inspect

    import rsjax
    from rsjax import _oracles as _refsolve
    from rsjax.cli import build_parser

    sig = lambda f, name="tf": inspect.signature(f).parameters[name].default  # noqa: E731
    assert {
        sig(rsjax.simulate),
        sig(rsjax.gradient),
        sig(rsjax.settle),
        sig(rsjax.settle_surface),
        sig(_refsolve.scipy_hitting_time),
        sig(_refsolve.diffrax_hitting_time),
        sig(rsjax.tune, "verify_tf"),
    } == {600.0}
    assert rsjax._sweep.normalise({})["run"]["tf"] == 600.0  # a sweep without [run] tf
    parser = build_parser()
    for cmd in (["simulate"], ["settle"], ["grad", "--metric", "cost"], ["tune", "--count", "2"]):
        assert parser.parse_args(cmd).tf == 600.0, cmd
