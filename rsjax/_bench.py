"""``rsjax bench``: the standard throughput case for rsjax and the tools people would use instead,
all measured in one run on one machine. Each contender runs in its own subprocess, so its compile
time and peak resident memory are its own.

Standard case: 4096 initial conditions uniform on the unit sphere of R^5 (seeded), the paper's
parameters (18), RK4 at dt = 0.01 over 300 s, hitting times recorded. Work = N * tf / dt
trajectory-steps, counted whether or not a trajectory has converged.
"""

from __future__ import annotations

import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time

import numpy as np

from ._runtime import usable_cores
from ._ics import sample_ics

PAPER = dict(k_u=3.0, k_v=4.0, M=1.5, T=6.0, eps=0.05)


def standard_case(quick: bool = False) -> dict:
    return dict(n=1024 if quick else 4096, dt=0.01, tf=60.0 if quick else 300.0, seed=0, **PAPER)


def machine() -> dict:
    info = {"platform": platform.platform(), "python": platform.python_version(),
            "cores": usable_cores()}
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name") and "cpu" not in info:
                    info["cpu"] = line.split(":", 1)[1].strip()
                if line.startswith("flags") and "vector_extensions" not in info:
                    flags = line.split(":", 1)[1].split()
                    # the SIMD width XLA can use decides the ratios: name it beside every ratio
                    info["vector_extensions"] = sorted(f for f in flags if f.startswith(("avx", "sse4", "fma")))
    except OSError:
        pass
    try:
        import jax

        info["jax"] = jax.__version__
        from ._engine import fusion_mode

        info["xla_fusion"] = fusion_mode()   # "multi-output", or "barriers" where the option is missing
        from ._engine._fusion import prefer_vector_width

        info["prefer_vector_width"] = prefer_vector_width()   # what the engine asks XLA for
    except ImportError:
        pass
    return info


# ---- workers: each runs in a fresh subprocess --------------------------------------------------

def _rsjax(case, dtype, records=False, stiff_check=True, dip_check=True):
    import rsjax
    from rsjax import _engine
    from rsjax._params import steps_per_period
    from rsjax._reference import PAPER as REF

    n_dev = rsjax.use_all_cores()
    x0 = sample_ics(case["n"], 1.0, case["seed"], "sphere")
    prm = {k: np.full(case["n"], case[k]) for k in ("k_u", "k_v", "M", "T", "eps")}
    n_p = steps_per_period(case["T"], case["dt"])
    # records=False: hitting times (and status, final state) only, what the standard case and the
    # C yardstick compute; the "-all-records" row adds max |x^|, peak |u|, |v| and the effort
    cfg = _engine.EngineConfig(reference=REF, dtype=dtype, records=records, stiff_check=stiff_check,
                               dip_check=dip_check)
    t0 = time.perf_counter()
    prep = _engine.prepare(cfg, x0, prm, n_p, case["tf"])
    compiled = prep.fn.lower(*prep.args).compile()
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(2):
        t0 = time.perf_counter()
        out = compiled(*prep.args)
        out = {k: v.block_until_ready() for k, v in out.items()}
        times.append(time.perf_counter() - t0)
    raw = prep.finish(out)
    hit = np.where(raw["status"] == _engine.CONVERGED, raw["hit_k"] * raw["h"] + raw["tau_hit"], np.nan)
    # new parameter values through the same shapes: nothing may recompile
    rsjax.simulate(x0[:8], rsjax.params(k_u=2.5), tf=6.0, dt=case["dt"])
    before = _engine.compiles()
    rsjax.simulate(x0[:8], rsjax.params(k_u=3.5, T=5.0), tf=9.0, dt=case["dt"])
    return dict(seconds=min(times), compile_s=compile_s, hits=hit, devices=n_dev,
                xla_fusion=_engine.fusion_mode(),
                recompiled_on_new_values=_engine.compiles() > before)


def _tol(case, tol):
    """The standard case at simulate(tol=): compiled by a first call, then timed; its hitting times
    against rsjax at dt = 0.001 over the trajectories it does not flag."""
    import rsjax

    rsjax.use_all_cores()
    x0 = sample_ics(case["n"], 1.0, case["seed"], "sphere")
    p = rsjax.params(**{k: case[k] for k in ("k_u", "k_v", "M", "T", "eps")})
    opts = rsjax.Options(records=False)
    t0 = time.perf_counter()
    rsjax.simulate(x0, p, tf=case["tf"], tol=tol, options=opts)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    sol = rsjax.simulate(x0, p, tf=case["tf"], tol=tol, options=opts)
    seconds = time.perf_counter() - t0
    fine = rsjax.simulate(x0, p, tf=case["tf"], dt=0.001, options=opts)
    ok = ~sol.near_miss & sol.converged & fine.converged
    return dict(seconds=seconds, compile_s=first - seconds, hits=sol.hitting_time,
                dt=sol.config["dt"], dt_min=sol.config["dt_min"], tol=tol,
                near_miss=int(sol.near_miss.sum()), tol_halvings=sol.config["tol_halvings"],
                max_abs_hit_diff_vs_dt_0001_s=float(np.max(np.abs(sol.hitting_time[ok] - fine.hitting_time[ok]))),
                status_mismatches_vs_dt_0001=int((sol.status[~sol.near_miss] != fine.status[~sol.near_miss]).sum()))


def _stiff_cost(case):
    """The same 256 sphere initial conditions over 600 s at dt 0.01: (a) at the paper's gains, tiled
    64 times, (b) over an 8 x 8 (k_u, k_v) grid log-spaced on [0.5, 20]^2 at the paper's M and T;
    both 16384 trajectories, both compiled first. The ratio (b)/(a) is the large gains' extra cost."""
    import rsjax

    rsjax.use_all_cores()
    n_ic = 64 if case.get("quick") else 256
    x0 = sample_ics(n_ic, 1.0, case["seed"], "sphere")
    g = np.geomspace(0.5, 20.0, 8)
    KU, KV = np.meshgrid(g, g, indexing="ij")
    opts = rsjax.Options(records=False, share_params=False)
    runs = {"paper": (np.tile(x0, (64, 1)), rsjax.params(k_u=np.full(64 * n_ic, 3.0))),
            "grid": (np.tile(x0, (64, 1)), rsjax.params(k_u=np.repeat(KU.ravel(), n_ic),
                                                        k_v=np.repeat(KV.ravel(), n_ic)))}
    secs = {}
    for name, (x, p) in runs.items():
        rsjax.simulate(x, p, tf=600.0, dt=0.01, options=opts)           # compile
        t0 = time.perf_counter()
        sol = rsjax.simulate(x, p, tf=600.0, dt=0.01, options=opts)
        secs[name] = time.perf_counter() - t0
    return dict(seconds=secs["grid"], compile_s=0.0, hits=sol.hitting_time * np.nan,
                seconds_paper_gains=secs["paper"], seconds_gain_grid=secs["grid"],
                cost_ratio=secs["grid"] / secs["paper"], trajectories=64 * n_ic, own_ics=True,
                tf=600.0)


def _diffrax(case, adaptive: bool):
    import diffrax
    import jax
    import jax.numpy as jnp
    import optimistix as optx

    import rsjax
    from rsjax._laws import closed_loop

    n = case["n"]
    x0 = jnp.asarray(sample_ics(n, 1.0, case["seed"], "sphere"))
    p = rsjax.params(**{k: case[k] for k in ("k_u", "k_v", "M", "T", "eps")})

    def rhs(t, y, args):
        return jnp.stack(list(closed_loop(t, rsjax.State(*y), p, switch=False)))

    def cond(t, y, args, **kw):
        return jnp.sum(y * y) - case["eps"] ** 2

    nsteps = int(round(case["tf"] / case["dt"]))
    if adaptive:
        ctrl = diffrax.PIDController(rtol=1e-8, atol=1e-10,
                                     jump_ts=jnp.arange(0.0, case["tf"] + 1e-9, case["T"] / 2))
        max_steps = 20 * nsteps
    else:
        ctrl = diffrax.ConstantStepSize()
        max_steps = nsteps + 2

    def one(y0):
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(rhs), diffrax.Tsit5(), 0.0, case["tf"], case["dt"], y0,
            stepsize_controller=ctrl, saveat=diffrax.SaveAt(t1=True), max_steps=max_steps,
            event=diffrax.Event(cond, root_finder=optx.Newton(rtol=1e-10, atol=1e-10)),
            throw=False)
        return sol.ts[-1], sol.event_mask

    fn = jax.jit(jax.vmap(one))
    t0 = time.perf_counter()
    compiled = fn.lower(x0).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    ts, mask = jax.block_until_ready(compiled(x0))
    seconds = time.perf_counter() - t0
    hit = np.where(np.asarray(mask), np.asarray(ts), np.nan)
    return dict(seconds=seconds, compile_s=compile_s, hits=hit)


def _scipy(case):
    import rsjax
    from rsjax._refsolve import scipy_hitting_time

    p = rsjax.params(**{k: case[k] for k in ("k_u", "k_v", "M", "T", "eps")})
    x0 = sample_ics(case["n"], 1.0, case["seed"], "sphere")
    hit = np.full(case["n"], np.nan)
    t0 = time.perf_counter()
    for i in range(case["n"]):
        t_hit, _ = scipy_hitting_time(x0[i], p, tf=case["tf"], method="RK45", rtol=1e-8, atol=1e-10)
        if t_hit is not None:
            hit[i] = t_hit
    return dict(seconds=time.perf_counter() - t0, compile_s=0.0, hits=hit)


def _numba(case):
    import numba

    k_u, k_v, M, T, eps = (case[k] for k in ("k_u", "k_v", "M", "T", "eps"))
    dt, nsteps = case["dt"], int(round(case["tf"] / case["dt"]))

    @numba.njit(inline="always")
    def rhs(t, s0, s1, s2, s3, s4):
        w = 4 * np.pi / T
        ph = t % T
        sn, a = M * np.sin(w * ph), (1 - np.cos(w * ph)) * M / w
        if ph < T / 2:
            ur, vr, xr, yr = sn, 0.0, a, 0.0
        else:
            ur, vr, xr, yr = 0.0, sn, 0.0, a
        P = s2 + s0 * s3 + s1 * s4
        u = ur - vr * P - k_u * (s0 - xr)
        v = vr - k_v * (s1 - yr + s0 * P)
        return u, v, s0 * v, s0 * s0 * v, s0 * s1 * v

    @numba.njit(parallel=True, fastmath=False)
    def run(X, hit):
        for i in numba.prange(X.shape[0]):
            s0, s1, s2, s3, s4 = X[i, 0], X[i, 1], X[i, 2], X[i, 3], X[i, 4]
            for k in range(nsteps):
                t = k * dt
                if s0 * s0 + s1 * s1 + s2 * s2 + s3 * s3 + s4 * s4 < eps * eps:
                    hit[i] = t
                    break
                a0, a1, a2, a3, a4 = rhs(t, s0, s1, s2, s3, s4)
                h2 = 0.5 * dt
                b0, b1, b2, b3, b4 = rhs(t + h2, s0 + h2 * a0, s1 + h2 * a1, s2 + h2 * a2,
                                         s3 + h2 * a3, s4 + h2 * a4)
                c0, c1, c2, c3, c4 = rhs(t + h2, s0 + h2 * b0, s1 + h2 * b1, s2 + h2 * b2,
                                         s3 + h2 * b3, s4 + h2 * b4)
                d0, d1, d2, d3, d4 = rhs(t + dt, s0 + dt * c0, s1 + dt * c1, s2 + dt * c2,
                                         s3 + dt * c3, s4 + dt * c4)
                w6 = dt / 6
                s0 += w6 * (a0 + 2 * b0 + 2 * c0 + d0)
                s1 += w6 * (a1 + 2 * b1 + 2 * c1 + d1)
                s2 += w6 * (a2 + 2 * b2 + 2 * c2 + d2)
                s3 += w6 * (a3 + 2 * b3 + 2 * c3 + d3)
                s4 += w6 * (a4 + 2 * b4 + 2 * c4 + d4)

    X = sample_ics(case["n"], 1.0, case["seed"], "sphere")
    hit = np.full(case["n"], np.nan)
    t0 = time.perf_counter()
    run(X[:2].copy(), hit[:2].copy())
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    run(X, hit)
    return dict(seconds=time.perf_counter() - t0, compile_s=compile_s, hits=hit)


def _yardstick(case, source):
    exe = os.path.join(tempfile.mkdtemp(prefix="rsjax-yardstick-"), "yardstick")
    subprocess.run(["gcc", "-O3", "-march=native", "-ffast-math", "-fno-finite-math-only", "-fopenmp",
                    source, "-o", exe, "-lm"], check=True)
    hitfile = exe + ".hits"
    out = subprocess.run([exe, str(case["n"]), str(case["dt"]), str(case["tf"]), "1", "1", hitfile],
                         check=True, capture_output=True, text=True).stdout
    res = json.loads(out)
    hits = np.fromfile(hitfile, dtype=np.float64)
    return dict(seconds=res["seconds"], compile_s=0.0, hits=np.where(hits < 0, np.nan, hits),
                own_ics=True)


def _early_exit(case, block=None):
    """Work follows the active trajectories: a batch where 90% converge by 150 s and 10% need up to
    400 s, against the same batch run to 400 s with nothing allowed to converge (eps tiny)."""
    import rsjax

    rsjax.use_all_cores()
    pool = sample_ics(4 * case["n"], 1.0, case["seed"] + 1, "sphere")
    p = rsjax.params(**{k: case[k] for k in ("k_u", "k_v", "M", "T", "eps")})
    first = rsjax.simulate(pool, p, tf=400.0, dt=case["dt"])
    ht = first.hitting_time
    fast = np.flatnonzero(first.converged & (ht < 150.0))
    slow = np.flatnonzero(first.converged & (ht > 300.0))
    n_slow = max(1, case["n"] // 10)
    if fast.size < case["n"] - n_slow or slow.size < n_slow:
        raise RuntimeError("not enough fast/slow initial conditions in the pool")
    x0 = np.concatenate([pool[fast[: case["n"] - n_slow]], pool[slow[:n_slow]]])
    timings = {}
    opts = rsjax.Options(**({"block": int(block)} if block else {}))
    for name, prm in (("mixed", p), ("all_to_400s", p._replace(eps=1e-12))):
        rsjax.simulate(x0, prm, tf=400.0, dt=case["dt"], options=opts)          # compile
        t0 = time.perf_counter()
        sol = rsjax.simulate(x0, prm, tf=400.0, dt=case["dt"], options=opts)
        timings[name] = time.perf_counter() - t0
    return dict(seconds=timings["mixed"], compile_s=0.0, hits=sol.hitting_time * np.nan,
                cost_ratio=timings["mixed"] / timings["all_to_400s"],
                max_hit_fast=float(ht[fast[: case["n"] - n_slow]].max()),
                min_hit_slow=float(ht[slow[:n_slow]].min()), own_ics=True)


WORKERS = {
    "early-exit-90-10": lambda c, a: _early_exit(c, a),
    "rsjax-float64": lambda c, a: _rsjax(c, "float64"),
    "rsjax-float32": lambda c, a: _rsjax(c, "float32"),
    "rsjax-float64-all-records": lambda c, a: _rsjax(c, "float64", records=True),
    "rsjax-float64-no-stiffness-check": lambda c, a: _rsjax(c, "float64", stiff_check=False),
    "rsjax-float64-no-dip-check": lambda c, a: _rsjax(c, "float64", dip_check=False),
    "rsjax-tol-1e-3": lambda c, a: _tol(c, 1e-3),
    "stiff-cost-8x8-gains": lambda c, a: _stiff_cost(c),
    "diffrax-tsit5-fixed": lambda c, a: _diffrax(c, adaptive=False),
    "diffrax-tsit5-adaptive": lambda c, a: _diffrax(c, adaptive=True),
    "scipy-rk45": lambda c, a: _scipy(c),
    "numba-rk4": lambda c, a: _numba(c),
    "c-yardstick": lambda c, a: _yardstick(c, a),
}


NOTES = {
    "rsjax-float64-all-records": "also tracks max |x^|, peak |u|, |v| and the control effort on every step",
    "rsjax-float64-no-stiffness-check": ("without the per-step stiffness bound: its ratio to rsjax-float64 "
                                         "is what the stiffness-safe integration costs"),
    "early-exit-90-10": ("cost of the 90%/10% batch relative to running the same batch to 400 s; "
                         "traj_steps_per_s counts N * 400 s / dt as work"),
    "rsjax-float64-no-dip-check": ("without the test for entries between grid points: its ratio to "
                                   "rsjax-float64 is what finding them costs"),
    "rsjax-tol-1e-3": ("simulate(tol=1e-3): steps chosen per trajectory and checked by step doubling; "
                       "traj_steps_per_s counts N * tf / 0.01 as work, so it compares wall times"),
    "stiff-cost-8x8-gains": ("cost_ratio: wall time per trajectory over the 8 x 8 (k_u, k_v) grid "
                             "against the paper's gains, 600 s at dt 0.01"),
}


def _worker_main(name: str, case_json: str, extra: str | None):
    case = json.loads(case_json)
    res = WORKERS[name](case, extra)
    res["hits"] = [None if not np.isfinite(h) else float(h) for h in res["hits"]]
    res["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print("RSJAX-BENCH " + json.dumps(res))


def _spawn(name, case, extra=None, timeout=3600):
    cmd = [sys.executable, "-m", "rsjax._bench", name, json.dumps(case)] + ([extra] if extra else [])
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    for line in p.stdout.splitlines():
        if line.startswith("RSJAX-BENCH "):
            return json.loads(line[len("RSJAX-BENCH "):])
    tail = (p.stderr or p.stdout).strip().splitlines()[-1:] or ["no output"]
    return {"error": tail[0][:300]}


def bench(quick: bool = False, peers: bool = True, yardstick: str | None = None, progress=None) -> dict:
    """Run the benchmark; returns {"case", "machine", "results"}."""
    case = standard_case(quick)
    plan = [("rsjax-float64", case), ("rsjax-float32", case), ("rsjax-float64-all-records", case),
            ("rsjax-float64-no-stiffness-check", case), ("rsjax-float64-no-dip-check", case),
            ("rsjax-tol-1e-3", case)]
    if yardstick:
        plan.append(("c-yardstick", case))
    if peers:
        small = dict(case, n=min(case["n"], 256 if quick else 1024))
        plan += [("diffrax-tsit5-fixed", small), ("diffrax-tsit5-adaptive", dict(small, n=min(64, small["n"]))),
                 ("scipy-rk45", dict(case, n=4 if quick else 16))]
        try:
            import numba  # noqa: F401

            plan.append(("numba-rk4", case))
        except ImportError:
            pass
    plan.append(("early-exit-90-10", dict(case, tf=400.0)))
    plan.append(("stiff-cost-8x8-gains", dict(case, tf=600.0, quick=quick)))
    results, ref_hits = [], None
    for name, c in plan:
        if progress:
            progress(f"running {name} (N={c['n']}) ...")
        r = _spawn(name, c, yardstick if name == "c-yardstick" else None)
        row = {"name": name, "n": c["n"]}
        if "error" in r:
            row["error"] = r["error"]
            results.append(row)
            continue
        work = r.get("trajectories", c["n"]) * round(c["tf"] / c["dt"])
        row.update(traj_steps_per_s=work / r["seconds"], seconds=r["seconds"], compile_s=r["compile_s"],
                   peak_rss_mb=r["peak_rss_mb"])
        for key in ("devices", "xla_fusion", "recompiled_on_new_values", "cost_ratio", "max_hit_fast",
                    "min_hit_slow", "dt", "dt_min", "tol", "near_miss", "tol_halvings",
                    "max_abs_hit_diff_vs_dt_0001_s", "status_mismatches_vs_dt_0001",
                    "seconds_paper_gains", "seconds_gain_grid", "trajectories"):
            if key in r:
                row[key] = r[key]
        hits = np.array([np.nan if h is None else h for h in r["hits"]])
        if name == "rsjax-float64":
            ref_hits = hits
        if name != "rsjax-float64" and ref_hits is not None and not r.get("own_ics"):
            m = min(len(hits), len(ref_hits))
            a, b = hits[:m], ref_hits[:m]
            both = np.isfinite(a) & np.isfinite(b)
            row["max_abs_hit_diff_s"] = float(np.max(np.abs(a[both] - b[both]))) if both.any() else None
            row["status_mismatches"] = int((np.isfinite(a) != np.isfinite(b)).sum())
        elif name == "c-yardstick":
            row["note"] = ("its own initial conditions (same distribution), the first one the paper's: "
                           f"hit time {hits[0]:.4f} s, quantised to the step")
        if name in NOTES:
            row["note"] = NOTES[name]
        results.append(row)
    base = next((r["traj_steps_per_s"] for r in results if r["name"] == "rsjax-float64" and "error" not in r), None)
    c_rate = next((r["traj_steps_per_s"] for r in results if r["name"] == "c-yardstick" and "error" not in r), None)
    for r in results:
        if base and "traj_steps_per_s" in r:
            r["ratio_to_rsjax_float64"] = r["traj_steps_per_s"] / base
        if c_rate and "traj_steps_per_s" in r and r["name"] != "c-yardstick":
            # equal work counted, so for the tol row this is the yardstick's wall time over its own
            r["ratio_to_c_yardstick"] = r["traj_steps_per_s"] / c_rate
    return {"case": case, "machine": machine(), "results": results}


def format_table(report: dict) -> str:
    rows = [("name", "N", "traj-steps/s", "vs rsjax64", "compile s", "peak MB", "max |dt_hit| s")]
    for r in report["results"]:
        if "error" in r:
            rows.append((r["name"], str(r["n"]), "error: " + r["error"][:40], "", "", "", ""))
            continue
        d = r.get("max_abs_hit_diff_s")
        rows.append((r["name"], str(r["n"]), f"{r['traj_steps_per_s']:.3g}",
                     f"{r.get('ratio_to_rsjax_float64', float('nan')):.3g}", f"{r['compile_s']:.2f}",
                     f"{r['peak_rss_mb']:.0f}", "-" if d is None else f"{d:.2e}"))
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(row, widths)) for row in rows)


if __name__ == "__main__":
    _worker_main(sys.argv[1], sys.argv[2], sys.argv[3] if len(sys.argv) > 3 else None)
