"""``rsjax bench``: the standard throughput case for rsjax and the tools people would use instead,
all measured in one run on one machine. Each contender runs in its own subprocess, so its compile
time and peak resident memory are its own. ``plan_rows`` names the rows (``rsjax bench --list``),
``select`` picks some (``--only``) with the rows their ratios are to."""

from __future__ import annotations

import importlib.util
import json
import os
import resource
import subprocess
import sys

import numpy as np

from ._cases import machine, standard_case
from ._own import _early_exit, _explore_move, _landscape_tol, _public, _rsjax, _stiff_cost, _tol
from ._peers import _diffrax, _numba, _plain_rk4, _scipy, _scipy_dop853_steps, _yardstick, c_compiler
from ._tour import _explore_tour

WORKERS = {
    "early-exit-90-10": lambda c, a: _early_exit(c, a),
    "rsjax-float64": lambda c, a: _rsjax(c, "float64"),
    "simulate-float64": lambda c, a: _public(c, records=True),
    "simulate-float64-no-records": lambda c, a: _public(c, records=False),
    "rsjax-float32": lambda c, a: _rsjax(c, "float32"),
    "rsjax-float64-all-records": lambda c, a: _rsjax(c, "float64", records=True),
    "rsjax-float64-no-stiffness-check": lambda c, a: _rsjax(c, "float64", stiff_check=False),
    "rsjax-float64-no-dip-check": lambda c, a: _rsjax(c, "float64", dip_check=False),
    "rsjax-tol-1e-3": lambda c, a: _tol(c, 1e-3),
    "rsjax-tol-1e-6": lambda c, a: _tol(c, 1e-6),
    "scipy-dop853-steps": lambda c, a: _scipy_dop853_steps(c),
    "stiff-cost-8x8-gains": lambda c, a: _stiff_cost(c),
    "stiff-cost-8x8-gains-tol-1e-3": lambda c, a: _stiff_cost(c, tol=1e-3),
    "landscape-32x32-tol-1e-3": lambda c, a: _landscape_tol(c, a),
    "diffrax-tsit5-fixed": lambda c, a: _diffrax(c, adaptive=False),
    "diffrax-tsit5-adaptive": lambda c, a: _diffrax(c, adaptive=True),
    "scipy-rk45": lambda c, a: _scipy(c),
    "numba-rk4": lambda c, a: _numba(c),
    "c-yardstick": lambda c, a: _yardstick(c, a),
    "jax-plain-rk4": lambda c, a: _plain_rk4(c),
    "explore-move-256": lambda c, a: _explore_move(c, 256),
    "explore-move-1024": lambda c, a: _explore_move(c, 1024),
    "explore-tour-256": lambda c, a: _explore_tour(c, 256),
    "explore-tour-1024": lambda c, a: _explore_tour(c, 1024),
}


NOTES = {
    "rsjax-float64-all-records": "also tracks max |x^|, peak |u|, |v| and the control effort on every step",
    "rsjax-float64-no-stiffness-check": (
        "without the per-step stiffness bound: its ratio to rsjax-float64 "
        "is what the stiffness-safe integration costs"
    ),
    "early-exit-90-10": (
        "cost of the 90%/10% batch relative to running the same batch to 400 s; "
        "traj_steps_per_s counts N * 400 s / dt as work"
    ),
    "rsjax-float64-no-dip-check": (
        "without the test for entries between grid points: its ratio to "
        "rsjax-float64 is what finding them costs"
    ),
    "rsjax-tol-1e-3": (
        "simulate(tol=1e-3): per-trajectory adaptive steps of Dormand and Prince's 8(5,3) pair, "
        "certified by a second run at a 10x coarser tolerance (steps_per_trajectory_all_runs counts "
        "both and the refinements; attempt_hlo_ops: the StableHLO operations of one attempt); "
        "traj_steps_per_s counts N * tf / 0.01 as work, so it compares wall times"
    ),
    "simulate-float64": (
        "rsjax.simulate(x0, params, tf=300, dt=0.01) with its defaults, as a user calls it (records, "
        "checks, the certificate's screen, the Solution); seconds_over_engine_row: its seconds over "
        "the engine row's call (rsjax-float64: the engine alone, records off, so the ratio "
        "includes what the records cost), the two alternating in one process"
    ),
    "simulate-float64-no-records": "as simulate-float64, with Options(records=False)",
    "rsjax-tol-1e-6": "as rsjax-tol-1e-3, at tol=1e-6",
    "scipy-dop853-steps": (
        "a peer for the step counts: SciPy's DOP853 on the paper's initial condition, restarted at "
        "each half period; per rtol its steps, evaluations and hitting-time error against LSODA"
    ),
    "jax-plain-rk4": (
        "the simplest jit(vmap(fori_loop)) RK4 with the reference tabulated and no checks: "
        "what XLA:CPU itself reaches here; hit times quantised to the step"
    ),
    "explore-move-256": (
        "rsjax.explore with 256 initial conditions: seconds is the median latency of a slider move "
        "(settle, the slowest trajectory, Floquet where the gains moved, redrawing), compile_s the "
        "first answer's"
    ),
    "explore-move-1024": "as explore-move-256, with 1024 initial conditions",
    "landscape-32x32-tol-1e-3": (
        "rsjax.landscape over 32 x 32 (k_u, k_v) on [0.5, 20]^2, 256 ICs each, 600 s, tol=1e-3, no "
        "Floquet; ratio_to_c_same_work: the C yardstick's seconds on as many trajectories over 600 s "
        "at dt 0.01, over these"
    ),
    "stiff-cost-8x8-gains-tol-1e-3": "as stiff-cost-8x8-gains, at tol=1e-3 instead of dt 0.01",
    "explore-tour-256": (
        "rsjax.explore, 256 initial conditions, tf 600 s: the tour of the slider ranges' ends and corners "
        "(rsjax._explore._tour); move_s_max and slowest_move the slowest, compile_s the first answer's "
        "with every kernel built"
    ),
    "explore-tour-1024": "as explore-tour-256, with 1024 initial conditions",
    "stiff-cost-8x8-gains": (
        "cost_ratio: wall time per trajectory over the 8 x 8 (k_u, k_v) grid "
        "against the paper's gains, 600 s at dt 0.01"
    ),
}


def _worker_main(name: str, case_json: str, extra: str | None):
    case = json.loads(case_json)
    res = WORKERS[name](case, extra)
    res["hits"] = [None if not np.isfinite(h) else float(h) for h in res["hits"]]
    res["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print("RSJAX-BENCH " + json.dumps(res))


def _spawn(name, case, extra=None, timeout=3600):
    cmd = [sys.executable, "-m", "rsjax._bench", name, json.dumps(case)] + ([extra] if extra else [])
    # cold compiles: the engine's persistent compilation cache (on by default) stays off here
    env = {**os.environ, "RSJAX_CACHE_DIR": "off"}
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
    for line in p.stdout.splitlines():
        if line.startswith("RSJAX-BENCH "):
            return json.loads(line[len("RSJAX-BENCH ") :])
    tail = (p.stderr or p.stdout).strip().splitlines()[-1:] or ["no output"]
    return {"error": tail[0][:300]}


# what a row of the report copies from its worker's result, where the worker gives it
COPIED = (
    "devices",
    "xla_fusion",
    "recompiled_on_new_values",
    "cost_ratio",
    "failed",
    "max_hit_fast",
    "min_hit_slow",
    "dt",
    "dt_min",
    "tol",
    "near_miss",
    "tol_halvings",
    "steps_per_trajectory",
    "steps_per_trajectory_all_runs",
    "attempt_hlo_ops",
    "engine_seconds_same_process",
    "seconds_over_engine_row",
    "same_hits_as_engine_row",
    "dop853",
    "max_abs_hit_diff_vs_dt_0001_s",
    "status_mismatches_vs_dt_0001",
    "seconds_paper_gains",
    "seconds_c_yardstick_same_work",
    "ratio_to_c_same_work",
    "seconds_gain_grid",
    "trajectories",
    "move_s_median",
    "move_s_max",
    "moves",
    "stage_s_median",
    "slowest_move",
    "compiles_after_first_answer",
    "threads",
    "nonfinite",
)
BASE, C_ROW = "rsjax-float64", "c-yardstick"  # the rows every other row's ratios are to
PEERS = ("diffrax-tsit5-fixed", "diffrax-tsit5-adaptive", "scipy-rk45", "scipy-dop853-steps", "numba-rk4")
USES_C = (C_ROW, "landscape-32x32-tol-1e-3")  # the workers that build and run the C baseline


def plan_rows(quick: bool = False) -> list[tuple[str, dict]]:
    """Every row of the bench, in the order it runs, each with its case (the standard case, or
    the size the row runs at)."""
    case = standard_case(quick)
    small = dict(case, n=min(case["n"], 256 if quick else 1024))
    rows = [(name, case) for name in (BASE, "simulate-float64", "simulate-float64-no-records")]
    rows += [(name, case) for name in ("rsjax-float32", "rsjax-float64-all-records")]
    rows += [(f"rsjax-float64-no-{check}-check", case) for check in ("stiffness", "dip")]
    rows += [("rsjax-tol-1e-3", case), ("rsjax-tol-1e-6", case), ("jax-plain-rk4", case), (C_ROW, case)]
    rows += [
        ("diffrax-tsit5-fixed", small),
        ("diffrax-tsit5-adaptive", dict(small, n=min(64, small["n"]))),
        ("scipy-rk45", dict(case, n=4 if quick else 16)),
        ("scipy-dop853-steps", dict(case, n=1)),
        ("numba-rk4", case),
        ("early-exit-90-10", dict(case, tf=400.0)),
        ("explore-move-256", dict(case, n=256)),
        ("explore-move-1024", dict(case, n=1024)),
    ]
    rows += [(f"explore-tour-{n}", dict(case, n=n, tf=600.0)) for n in (256, 1024)]
    big = dict(case, tf=600.0, quick=quick)
    rows += [(name, big) for name in ("stiff-cost-8x8-gains", "stiff-cost-8x8-gains-tol-1e-3")]
    return rows + [("landscape-32x32-tol-1e-3", big)]


def unavailable(name: str) -> str | None:
    """Why the row cannot run on this machine (one line), or None where it can."""
    if name == "numba-rk4" and importlib.util.find_spec("numba") is None:
        return 'needs Numba (pip install "rsjax[bench]")'
    if name == C_ROW and c_compiler() is None:
        return "no C compiler (set CC, or install cc, gcc or clang)"
    return None


def select(rows: list, only=None, peers: bool = True) -> list:
    """The rows to run: all (without the peers where ``peers`` is false), or those named in
    ``only`` and the rows their ratios are to (rsjax-float64 and the C yardstick), in the bench's
    order. ValueError naming ``only`` for a name that is no row."""
    if only is None:
        return [r for r in rows if peers or r[0] not in PEERS]
    names = [r[0] for r in rows]
    unknown = [n for n in only if n not in names]
    if unknown or not only:
        raise ValueError(f"only: no row {unknown[0] if unknown else ''!r} (rsjax bench --list names them)")
    wanted = set(only) | {BASE, C_ROW}
    return [r for r in rows if r[0] in wanted]


def _row(name: str, c: dict, r: dict) -> dict:
    """A report row from a worker's result: the rate over the work the case counts, and what
    the worker measured beside it."""
    row = {"name": name, "n": c["n"]}
    if "error" in r:
        return dict(row, error=r["error"])
    work = r.get("trajectories", c["n"]) * round(c["tf"] / c["dt"])
    row.update(
        traj_steps_per_s=work / r["seconds"],
        seconds=r["seconds"],
        compile_s=r["compile_s"],
        peak_rss_mb=r["peak_rss_mb"],
    )
    row.update({key: r[key] for key in COPIED if key in r})
    if name == C_ROW and r.get("own_ics"):  # an external yardstick, --yardstick PATH
        hits = r["hits"]
        row["note"] = (
            "its own initial conditions (same distribution), the first one the paper's: "
            f"hit time {hits[0]:.4f} s, quantised to the step"
        )
    elif name == C_ROW:
        row["note"] = (
            "rsjax/_bench/rk4.c, built here with the system's C compiler: RK4 on the same initial "
            "conditions and steps, every trajectory every step (frozen once inside), OpenMP threads "
            "over SIMD blocks of lanes; hit times quantised to the step"
        )
    if name in NOTES:
        row["note"] = NOTES[name]
    return row


def _hit_diffs(row: dict, hits, ref_hits) -> None:
    """The largest hitting-time difference from rsjax-float64 over the lanes both converge on,
    and how many lanes converge in one and not the other."""
    m = min(len(hits), len(ref_hits))
    a, b = hits[:m], ref_hits[:m]
    both = np.isfinite(a) & np.isfinite(b)
    row["max_abs_hit_diff_s"] = float(np.max(np.abs(a[both] - b[both]))) if both.any() else None
    row["status_mismatches"] = int((np.isfinite(a) != np.isfinite(b)).sum())


def _rate(results: list, name: str):
    return next((r["traj_steps_per_s"] for r in results if r["name"] == name and "error" not in r), None)


def _ratios(results: list) -> None:
    base, c_rate = _rate(results, BASE), _rate(results, C_ROW)
    for r in results:
        if base and "traj_steps_per_s" in r:
            r["ratio_to_rsjax_float64"] = r["traj_steps_per_s"] / base
        if c_rate and "traj_steps_per_s" in r and r["name"] != C_ROW:
            # equal work counted, so for the tol row this is the yardstick's wall time over its own
            r["ratio_to_c_yardstick"] = r["traj_steps_per_s"] / c_rate


def bench(
    quick: bool = False, peers: bool = True, yardstick: str | None = None, progress=None, only=None
) -> dict:
    """Run the benchmark; returns {"case", "machine", "results"} and, where a row cannot run
    here, "skipped" (name: why). ``only``: the names of the rows to run (with rsjax-float64 and
    the C yardstick, the rows the ratios are to); ``yardstick``: an external C yardstick's source
    in place of rsjax's own rk4.c."""
    if yardstick is not None and not os.path.isfile(yardstick):
        raise ValueError(f"yardstick: no such file: {yardstick}")
    plan = select(plan_rows(quick), only, peers)
    results, skipped, ref_hits = [], {}, None
    for name, c in plan:
        why = unavailable(name)
        if why:
            skipped[name] = why
            if progress:
                progress(f"{name}: skipped, {why}")
            continue
        if progress:
            progress(f"running {name} (N={c['n']}) ...")
        r = _spawn(name, c, yardstick if name in USES_C else None)
        row = _row(name, c, r)
        if "error" not in r:
            hits = np.array([np.nan if h is None else h for h in r["hits"]])
            if name == BASE:
                ref_hits = hits
            elif ref_hits is not None and not r.get("own_ics"):
                _hit_diffs(row, hits, ref_hits)
        results.append(row)
    _ratios(results)
    report = {"case": standard_case(quick), "machine": machine(), "results": results}
    return dict(report, skipped=skipped) if skipped else report


def list_rows(quick: bool = False) -> list[str]:
    """One line per row: its name, its N and, where it cannot run here, why."""
    out = []
    for name, c in plan_rows(quick):
        why = unavailable(name)
        out.append(f"{name}  N={c['n']}" + (f"  (skipped here: {why})" if why else ""))
    return out


def format_table(report: dict) -> str:
    rows = [("name", "N", "traj-steps/s", "vs rsjax64", "compile s", "peak MB", "max |dt_hit| s")]
    for r in report["results"]:
        if "error" in r:
            rows.append((r["name"], str(r["n"]), "error: " + r["error"][:40], "", "", "", ""))
            continue
        d = r.get("max_abs_hit_diff_s")
        rows.append(
            (
                r["name"],
                str(r["n"]),
                f"{r['traj_steps_per_s']:.3g}",
                f"{r.get('ratio_to_rsjax_float64', float('nan')):.3g}",
                f"{r['compile_s']:.2f}",
                f"{r['peak_rss_mb']:.0f}",
                "-" if d is None else f"{d:.2e}",
            )
        )
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(row, widths)) for row in rows)
