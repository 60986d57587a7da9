"""Benchmark workers for rsjax itself: the standard case in float64 and float32, with and without
the per-step records and checks, tol, the cost of large gains, and early exit. Each runs in a fresh
subprocess (rsjax._bench._run)."""

from __future__ import annotations

import time

import numpy as np

from .._ics import sample_ics
from ._cases import timed


def _answered(ex):
    """The explorer's answer, which explore(background=False) has drawn before it returns."""
    answer = ex.answer
    assert answer is not None, "explore(background=False) returned before its first answer"
    return answer


def _engine_call(case, dtype="float64", records=False, stiff_check=True, dip_check=True):
    """The engine row's call on the standard case: the engine alone, every lane's parameters
    given, and (records=False) hitting times, status and final state only, what the C yardstick
    computes; the "-all-records" row adds max |x^|, peak |u|, |v| and the effort."""
    from rsjax import _engine
    from rsjax._params import Params, steps_per_period
    from rsjax._reference import PAPER as REF

    x0 = sample_ics(case["n"], 1.0, case["seed"], "sphere")
    prm = Params(**{k: np.full(case["n"], case[k]) for k in ("k_u", "k_v", "M", "T", "eps")})
    n_p = steps_per_period(case["T"], case["dt"])
    cfg = _engine.EngineConfig(
        reference=REF, dtype=dtype, records=records, stiff_check=stiff_check, dip_check=dip_check
    )
    return lambda: _engine.run(cfg, x0, prm, n_p, case["tf"])


def _rsjax(case, dtype, records=False, stiff_check=True, dip_check=True):
    import rsjax
    from rsjax import _engine

    n_dev = rsjax.use_all_cores()
    x0 = sample_ics(case["n"], 1.0, case["seed"], "sphere")
    engine = _engine_call(case, dtype, records, stiff_check, dip_check)
    # cold compile = the first call minus the second (the same work, every kernel it needs built)
    runs = [timed(engine) for _ in range(3)]
    times, raw = [t for t, _ in runs], runs[-1][1]
    compile_s = times[0] - min(times[1:])
    hit = raw.hitting_time
    # new parameter values through the same shapes: nothing may recompile
    rsjax.simulate(x0[:8], rsjax.params(k_u=2.5), tf=6.0, dt=case["dt"])
    before = _engine.compiles()
    rsjax.simulate(x0[:8], rsjax.params(k_u=3.5, T=5.0), tf=9.0, dt=case["dt"])
    return dict(
        seconds=min(times[1:]),
        compile_s=compile_s,
        kernels=_engine.compiles(),
        kernel_compile_s=[list(k) for k in _engine.compile_times()],
        hits=hit,
        devices=n_dev,
        xla_fusion=_engine.fusion_mode(),
        recompiled_on_new_values=_engine.compiles() > before,
    )


def _public(case, records: bool):
    """The standard case as a user calls it: rsjax.simulate(x0, params, tf, dt) with its defaults
    (records=False: with Options(records=False)), compiled by a first call, then the best of three,
    each beside a call of the engine row's own (rsjax-float64's), alternating in this process: on a
    shared machine two processes can differ by more than what lies between the two calls."""
    import rsjax

    rsjax.use_all_cores()
    x0 = sample_ics(case["n"], 1.0, case["seed"], "sphere")
    p = rsjax.params(**{k: case[k] for k in ("k_u", "k_v", "M", "T", "eps")})
    opts = None if records else rsjax.Options(records=False)
    engine = _engine_call(case)

    def public():
        return rsjax.simulate(x0, p, tf=case["tf"], dt=case["dt"], options=opts)

    first, sol = timed(public)
    raw = timed(engine)[1]
    times, engine_times = [], []
    for _ in range(3):
        times.append(timed(public)[0])
        engine_times.append(timed(engine)[0])
    return dict(
        seconds=min(times),
        compile_s=first - min(times),
        engine_seconds_same_process=min(engine_times),
        seconds_over_engine_row=min(times) / min(engine_times),
        hits=sol.hitting_time,
        same_hits_as_engine_row=bool(np.array_equal(sol.hitting_time, raw.hitting_time, equal_nan=True)),
    )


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
    from rsjax import _engine
    from rsjax._engine._adaptive import attempt_ops
    from rsjax._reference import PAPER

    return dict(
        attempt_hlo_ops=attempt_ops(opts.pair, PAPER),
        seconds=seconds,
        compile_s=first - seconds,
        kernel_compile_s=[list(k) for k in _engine.compile_times()],
        hits=sol.hitting_time,
        dt=sol.dt,
        dt_min=sol.config["dt_min"],
        tol=tol,
        near_miss=int(sol.near_miss.sum()),
        tol_halvings=sol.config["tol_halvings"],
        steps_per_trajectory=sol.config["tol_steps"],
        steps_per_trajectory_all_runs=sol.config["tol_steps_all"],
        max_abs_hit_diff_vs_dt_0001_s=float(np.max(np.abs(sol.hitting_time[ok] - fine.hitting_time[ok]))),
        status_mismatches_vs_dt_0001=int((sol.status[~sol.near_miss] != fine.status[~sol.near_miss]).sum()),
    )


def _stiff_cost(case, tol=None):
    """The same 256 sphere initial conditions over 600 s at dt 0.01 (or at ``tol``): (a) at the
    paper's gains, tiled 64 times, (b) over an 8 x 8 (k_u, k_v) grid log-spaced on [0.5, 20]^2 at
    the paper's M and T; both 16384 trajectories, both compiled first. The ratio (b)/(a) is the
    large gains' extra cost."""
    import rsjax

    rsjax.use_all_cores()
    n_ic = 64 if case.get("quick") else 256
    x0 = sample_ics(n_ic, 1.0, case["seed"], "sphere")
    g = np.geomspace(0.5, 20.0, 8)
    KU, KV = np.meshgrid(g, g, indexing="ij")
    opts = rsjax.Options(records=False, share_params=False)
    runs = {
        "paper": (np.tile(x0, (64, 1)), rsjax.params(k_u=np.full(64 * n_ic, 3.0))),
        "grid": (
            np.tile(x0, (64, 1)),
            rsjax.params(k_u=np.repeat(KU.ravel(), n_ic), k_v=np.repeat(KV.ravel(), n_ic)),
        ),
    }
    secs, sols, dt = {}, {}, (0.01 if tol is None else None)
    for name, (x, p) in runs.items():
        rsjax.simulate(x, p, tf=600.0, dt=dt, tol=tol, options=opts)  # compile
        t0 = time.perf_counter()
        sols[name] = rsjax.simulate(x, p, tf=600.0, dt=dt, tol=tol, options=opts)
        secs[name] = time.perf_counter() - t0
    failed = sum(int(sol.failed.sum()) for sol in sols.values())
    return dict(
        failed=failed,
        seconds=secs["grid"],
        compile_s=0.0,
        hits=sols["grid"].hitting_time * np.nan,
        seconds_paper_gains=secs["paper"],
        seconds_gain_grid=secs["grid"],
        cost_ratio=secs["grid"] / secs["paper"],
        trajectories=64 * n_ic,
        own_ics=True,
        tf=600.0,
    )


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
    opts = rsjax.Options(block=int(block)) if block else rsjax.Options()
    for name, prm in (("mixed", p), ("all_to_400s", p._replace(eps=1e-12))):
        rsjax.simulate(x0, prm, tf=400.0, dt=case["dt"], options=opts)  # compile
        t0 = time.perf_counter()
        sol = rsjax.simulate(x0, prm, tf=400.0, dt=case["dt"], options=opts)
        timings[name] = time.perf_counter() - t0
    return dict(
        seconds=timings["mixed"],
        compile_s=0.0,
        hits=sol.hitting_time * np.nan,
        cost_ratio=timings["mixed"] / timings["all_to_400s"],
        max_hit_fast=float(ht[fast[: case["n"] - n_slow]].max()),
        min_hit_slow=float(ht[slow[:n_slow]].min()),
        own_ics=True,
    )


# the moves of the explorer row: each slider in turn, as a user sweeping the point would (the gain
# moves recompute the Floquet rate, the others reuse it)
EXPLORE_MOVES = (
    ("k_u", 2.5), ("k_v", 3.2), ("eps", 0.06), ("M", 1.3), ("radius", 0.8), ("T", 5.5),
    ("k_u", 3.4), ("k_v", 4.6), ("eps", 0.045), ("M", 1.6), ("radius", 1.0), ("T", 6.0),
)  # fmt: skip


def _explore_move(case, count: int):
    """Latency of an explorer move (rsjax.explore, answered in the calling thread): from setting a
    slider to the numbers and figures redrawn, over the same moves twice, timing the second round
    (the first builds what any setting needs); compiles during the timed round are counted."""
    import rsjax
    from rsjax import _engine

    n_dev = rsjax.use_all_cores()
    t0 = time.perf_counter()
    # landscape=None: no heatmap (explore's docstring; its signature leaves the parameter unannotated)
    ex = rsjax.explore(count=count, landscape=None, background=False, tf=case["tf"], dt=case["dt"])  # pyright: ignore[reportArgumentType]
    first = time.perf_counter() - t0
    for name, value in EXPLORE_MOVES:
        ex.set(**{name: value})
    before = _engine.compiles()
    times, stages = [], []
    for name, value in EXPLORE_MOVES:
        t0 = time.perf_counter()
        ex.set(**{name: value})
        times.append(time.perf_counter() - t0)
        stages.append(ex.seconds)
    med = lambda k: float(np.median([s[k] for s in stages]))
    return dict(
        seconds=float(np.median(times)),
        compile_s=first,
        hits=_answered(ex).settle.hitting_times,
        trajectories=count,
        own_ics=True,
        devices=n_dev,
        recompiled_on_new_values=_engine.compiles() > before,
        move_s_median=float(np.median(times)),
        move_s_max=float(np.max(times)),
        moves=len(times),
        stage_s_median={k: med(k) for k in ("settle", "slowest", "floquet", "drawing")},
    )


def _landscape_tol(case, yardstick=None):
    """A (k_u, k_v) landscape at tol=1e-3 without Floquet: 32 x 32 gains log-spaced on [0.5, 20]^2,
    256 sphere initial conditions each, 600 s (262,144 trajectories; quick: 4 x 4 x 16), after a
    small one has compiled the kernels; beside it, where there is a C compiler, the C yardstick
    (rsjax's own, or the source given) on the same number of trajectories over the same 600 s at
    dt 0.01, in this process's turn (the ratio of the two is the row's aim: at most 1)."""
    import rsjax

    from ._peers import _yardstick, c_compiler

    rsjax.use_all_cores()
    side, count = (4, 16) if case.get("quick") else (32, 256)
    g = np.geomspace(0.5, 20.0, side)
    rsjax.landscape(k_u=g[:2], k_v=g[:2], count=8, tf=60.0, tol=1e-3, floquet=False)
    t0 = time.perf_counter()
    land = rsjax.landscape(k_u=g, k_v=g, count=count, tf=600.0, tol=1e-3, floquet=False)
    seconds = time.perf_counter() - t0
    n = side * side * count
    out = dict(seconds=seconds, compile_s=0.0, hits=[], trajectories=n, own_ics=True)
    ds = land.dataset
    if "near_miss" in ds:
        out["near_miss"] = int(np.asarray(ds["near_miss"]).sum())
    if c_compiler() is not None:
        c = _yardstick(dict(case, n=n, tf=600.0), yardstick)
        out["seconds_c_yardstick_same_work"] = c["seconds"]
        out["ratio_to_c_same_work"] = c["seconds"] / seconds
    return out
