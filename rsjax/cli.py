"""The ``rsjax`` command line: a thin layer over the API. Bad input exits with status 2 and one
line on stderr naming the parameter."""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

from ._ics import load_ics
from ._params import PAPER_X0


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump, exit 2
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(2)


def _add_params(p, with_eps=True):
    p.add_argument("--ku", type=float, default=3.0, help="gain k_u (default 3)")
    p.add_argument("--kv", type=float, default=4.0, help="gain k_v (default 4)")
    p.add_argument("--M", type=float, default=1.5, help="reference amplitude M (default 1.5)")
    p.add_argument("--T", type=float, default=6.0, help="reference period T (default 6)")
    if with_eps:
        p.add_argument("--eps", type=float, default=0.05, help="switch radius eps (default 0.05)")


def _add_step(p):
    """--dt or --tol (argparse refuses both, exit 2), and --near-miss-margin."""
    g = p.add_mutually_exclusive_group()
    g.add_argument("--dt", type=float, default=None, help="step in seconds (default 0.01)")
    g.add_argument("--tol", type=float, metavar="SECONDS",
                   help="instead of --dt: each trajectory's step is chosen so that its hitting time is "
                        "within SECONDS, checked by step doubling (else it is flagged near miss)")
    p.add_argument("--near-miss-margin", type=float, default=1e-4, metavar="DELTA",
                   help="flag a hitting time whose entry or earlier approach is within DELTA * eps of "
                        "eps (default 1e-4)")


def _params(a):
    from ._params import Params

    return Params(k_u=a.ku, k_v=a.kv, M=a.M, T=a.T, eps=getattr(a, "eps", 0.05))


def _save_figure(out_dir, name, draw, figsize=(7, 4), ncols=1):
    """Draw into a fresh Agg figure with ``draw(ax)``, save it as out_dir/name, return the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(out_dir, exist_ok=True)
    fig, ax = plt.subplots(1, ncols, figsize=figsize)
    draw(ax)
    fig.tight_layout()
    path = os.path.join(out_dir, name)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _cmd_paper(a):
    from ._plot._paper import reproduce

    res = reproduce(out_dir=a.out)
    if a.json:
        print(json.dumps(res))
    else:
        print(f"hitting time: {res['hitting_time']:.6f} s ({res['status']})")
        print("final state:  (" + ", ".join(f"{v:.6f}" for v in res["final_state"]) + ")")
        print(f"|final state| = {res['final_norm']:.6f}, peak |u| = {res['peak_u']:.4f}, "
              f"peak |v| = {res['peak_v']:.4f}")
        for p in res["figures"]:
            print(f"figure: {p}")


def _cmd_simulate(a):
    from ._simulate import Options, simulate

    if a.x0 is not None and a.ics is not None:
        raise ValueError("--x0: give either --x0 or --ics, not both")
    x0 = load_ics(a.ics) if a.ics else np.asarray(a.x0 if a.x0 is not None else PAPER_X0)
    sol = simulate(x0, _params(a), tf=a.tf, dt=a.dt, tol=a.tol, reference=a.reference,
                   options=Options(dtype=a.dtype, near_miss_margin=a.near_miss_margin))
    d = sol.to_dict()
    if a.json:
        print(json.dumps(d))
    else:
        s, c = d["summary"], d["config"]
        print(f"{s['count']} trajectories: {s['converged']} converged, {s['not_converged']} not "
              f"converged, {s['failed']} failed; {s['near_miss']} near misses (margin "
              f"{c['near_miss_margin']:g})")
        if c.get("tol") is not None:
            print(f"step for tol {c['tol']:g} s: dt {c['dt']:g} s (smallest {c['dt_min']:g} s); "
                  f"{c['tol_halvings']} trajectories needed a finer step, {c['tol_unverified']} "
                  f"could not be verified (flagged near miss)")
        if s["hitting_time_max_converged"] is not None:
            worst = (f"{s['hitting_time_max']:.4f} s" if s["hitting_time_max"] is not None else
                     f"inf ({s['count'] - s['converged']} did not converge within tf={c['tf']:g} s)")
            print(f"worst hitting time: {worst}; over the converged only: max "
                  f"{s['hitting_time_max_converged']:.4f} s, median {s['hitting_time_median']:.4f} s")
        for i, (t, st, nm) in enumerate(zip(d["hitting_time"][:10], d["status"][:10], d["near_miss"])):
            print(f"  [{i}] {st}: " + (f"{t:.6f} s" if t is not None else "-")
                  + (" (near miss)" if nm else ""))


def _cmd_floquet(a):
    from ._floquet import floquet
    from ._params import Params

    grid = np.meshgrid(np.asarray(a.ku, float), np.asarray(a.kv, float), np.asarray(a.M, float),
                       np.asarray(a.T, float), indexing="ij")
    f = floquet(Params(*grid, eps=1.0))
    single = f.spectral_radius.size == 1
    pick = (lambda v: v.reshape(-1)[0]) if single else (lambda v: v)
    mult = np.stack([f.multipliers.real, f.multipliers.imag], axis=-1)
    out = {"spectral_radius": np.asarray(pick(f.spectral_radius)).tolist(),
           "multipliers": (mult.reshape(-1, 5, 2)[0] if single else mult).tolist(),
           "efold_time": np.asarray(pick(f.efold_time)).tolist(),
           "steps_per_period": np.asarray(pick(f.steps)).tolist(),
           "grid": {"k_u": list(a.ku), "k_v": list(a.kv), "M": list(a.M), "T": list(a.T)}}
    if a.json:
        print(json.dumps(out))
    else:
        for idx in np.ndindex(f.spectral_radius.shape):
            g = tuple(float(grid[i][idx]) for i in range(4))
            print(f"k_u={g[0]:g} k_v={g[1]:g} M={g[2]:g} T={g[3]:g}: rho={f.spectral_radius[idx]:.6f} "
                  f"e-fold {f.efold_time[idx]:.2f} s")


def _cmd_settle(a):
    from ._settle import settle

    if a.surface_eps or a.surface_r:
        return _settle_surface(a)
    from ._simulate import Options

    res = settle(a.eps, a.r, samples=a.samples, seed=a.seed, params=_params(a), tf=a.tf, dt=a.dt,
                 tol=a.tol, adversarial=a.adversarial, measure=a.measure, confidence=a.confidence,
                 options=Options(records=False, near_miss_margin=a.near_miss_margin))
    d = res.to_dict()
    if a.out:
        d["figures"] = [_save_figure(a.out, "survival.png", lambda ax: res.plot(ax=ax))]
    if a.json:
        print(json.dumps(d))
        return
    n_adv = f" and {res.adversarial['simulations']} adversarial candidates" if res.adversarial else ""
    est = "none converged" if res.T_estimate is None else f"{res.T_estimate:.4f} s"
    print(f"T(eps={res.eps:g}, r={res.r:g}) >= {est}: a lower bound, the largest hitting time found "
          f"in {res.samples} draws{n_adv}; not converged: {res.not_converged_fraction:.2%}")
    print(f"measure: {d['measure_description']}")
    if res.worst_verified is not None:
        ref = res.worst_hitting_time_reference
        print(f"worst case re-solved by LSODA (rtol 1e-10): "
              + ("no entry within tf" if ref is None else f"{ref:.4f} s")
              + ("; verified" if res.worst_verified else
                 f"; NOT verified: differs by more than {d['verify_tolerance']:g} s"))
    if res.exceedance is not None:
        e = res.exceedance
        print(f"with confidence {e['confidence']:g}, less than {e['probability']:.3%} of the measure has "
              f"a hitting time above {e['threshold']:.4f} s (from {e['samples']} draws, "
              f"{e['draws_above']} above it)")
    if res.tol is not None:
        print(f"step for tol {res.tol:g} s: dt up to {res.dt:g} s")
    print(f"near misses among the samples: {res.near_miss}"
          + ("" if res.worst_near_miss is None else
             f"; the worst case is {'' if res.worst_near_miss else 'not '}a near miss"))
    fmt = (lambda v: "beyond tf" if v is None else f"{v:.4f}")
    for q, v in d["quantiles"].items():
        if float(q) < 1:
            print(f"  quantile {q}: {fmt(v['value'])} s  ({v['confidence']:.0%} CI {fmt(v['ci_low'])} .. "
                  f"{fmt(v['ci_high'])}, order statistics)")
        else:
            print(f"  quantile {q} (the sample maximum): {fmt(v['value'])} s, a lower bound, no interval")
    for note in d["notes"]:
        print("note: " + note)


def _cmd_sweep(a):
    from ._executors import ChunkFailed
    from ._store import default_store_path
    from ._sweep import (
        best_point,
        initial_conditions,
        load_config,
        plot_landscape,
        run_sweep,
    )

    cfg = load_config(a.config)
    if a.out:
        if not a.out.endswith((".nc", ".zarr")):
            raise ValueError(f"--out: must end in .nc or .zarr, got {a.out!r}")
        cfg["output"]["path"] = a.out
    if a.chunk_size is not None and a.chunk_size < 1:
        raise ValueError(f"--chunk-size: must be a positive integer, got {a.chunk_size}")
    if a.workers is not None and a.workers < 1:
        raise ValueError(f"--workers: must be a positive integer, got {a.workers}")
    if a.executor != "dask" and (a.scheduler or a.workers):
        raise ValueError(f"{'--scheduler' if a.scheduler else '--workers'}: needs --executor dask")
    if a.scheduler and a.workers:
        raise ValueError("--workers: starts a local cluster; give either --workers or --scheduler")
    path = cfg["output"]["path"]
    store = a.store or default_store_path(path)
    note = (lambda m: None) if a.quiet else (lambda m: print(m, file=sys.stderr))
    if not a.quiet:
        n_ic = len(initial_conditions(cfg["initial_conditions"]))
        n = int(np.prod([len(v) for v in cfg["grid"].values()]))
        if a.executor == "local":
            where = "this process"
        else:
            where = a.scheduler or (f"{a.workers} local Dask workers" if a.workers
                                    else "local Dask workers, one per core")
        note(f"sweep: {n} grid points x {n_ic} initial conditions = {n * n_ic} trajectories on {where} "
             f"-> {path} (chunk store {store})")
    try:
        ds = run_sweep(cfg, output=path, store=store, chunk_size=a.chunk_size, executor=a.executor,
                       scheduler=a.scheduler, workers=a.workers, overwrite=a.overwrite,
                       progress=not a.quiet, log=note)
    except (OSError, ChunkFailed) as e:   # a full disk, a lost store, a chunk that kills workers:
        msg = e.strerror if isinstance(e, OSError) and e.strerror else str(e)   # it says what is kept
        sys.stderr.write(f"rsjax sweep: error: {msg}\n")
        raise SystemExit(1) from None
    except KeyboardInterrupt:
        sys.stderr.write(f"rsjax sweep: interrupted; the finished chunks are kept in {store}, and a "
                         f"rerun of the same command resumes from them\n")
        raise SystemExit(130) from None
    bound = cfg["run"].get("peak_control_bound")
    figs = plot_landscape(ds, os.path.splitext(path)[0] + "_plots", bound)
    best = best_point(ds, bound)
    out = {"output": path, "store": store, "figures": figs, "best": best,
           "elapsed_s": ds.attrs["elapsed_s"]}
    if a.json:
        print(json.dumps(out))
        return
    print(f"wrote {path} ({ds.attrs['elapsed_s']:.1f} s); best worst-case hitting time: "
          + (f"{best['hitting_time_max']:.2f} s at {best['params']} (peak control "
             f"{best['peak_control_max']:.3f}" + ("; a near miss: it can move by about T/2" if
                                                  best.get("near_miss") else "") + ")"
             if best["found"] else "none where every IC converged"))
    if best["found"] and "exceedance" in best:
        n_ic = ds.sizes["ic"]
        print(f"  a lower bound from {n_ic} ICs: with confidence 0.95 less than {best['exceedance']:.2%} "
              f"of the IC measure ({ds.attrs['measure']}) exceeds it")
        iv = (lambda v: "[" + ", ".join("inf" if x is None else f"{x:.1f}" for x in v) + "] s")  # noqa: E731
        if best["runner_up"] is not None:
            ru = best["runner_up"]
            print(f"  q0.9 {best['q90']:.1f} s, 95% interval {iv(best['q90_interval'])}; runner-up "
                  f"{ru['hitting_time_max']:.2f} s at {ru['params']}, q0.9 interval {iv(ru['q90_interval'])}: "
                  + ("the intervals overlap, the sample cannot tell them apart"
                     if best["overlaps_runner_up"] else "the intervals do not overlap"))


def _settle_surface(a):
    from ._settle import plot_surface, settle_surface

    from ._simulate import Options

    surf = settle_surface(a.surface_eps or [a.eps], a.surface_r or [a.r], samples=a.samples,
                          seed=a.seed, measure=a.measure, params=_params(a), tf=a.tf, dt=a.dt, tol=a.tol,
                          options=Options(records=False, near_miss_margin=a.near_miss_margin))
    d = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in surf.items()}
    for k in ("T_estimate", "exceedance"):
        d[k] = [[None if not np.isfinite(x) else x for x in row] for row in surf[k]]
    if a.out:
        d["figures"] = [_save_figure(a.out, "settle_surface.png", lambda ax: plot_surface(surf, ax=ax))]
    if a.json:
        print(json.dumps(d))
    else:
        for i, e in enumerate(surf["eps"]):
            for j, r in enumerate(surf["r"]):
                print(f"eps={e:g} r={r:g}: T >= {surf['T_estimate'][i, j]:.1f} s "
                      f"(Floquet {surf['floquet_prediction'][i, j]:.1f} s); "
                      f"{surf['near_miss'][i, j]} near misses")


def _initial_conditions(a, default_paper=True):
    """--x0 | --ics FILE | --r R --count N --seed S: exactly one source of initial conditions."""
    given = [a.x0 is not None, a.ics is not None, a.count is not None]
    if sum(given) > 1:
        raise ValueError("initial_state: give one of --x0, --ics, or --r/--count/--seed")
    if a.ics is not None:
        return load_ics(a.ics)
    if a.count is not None:
        from ._ics import sample_ics

        if a.count < 1:
            raise ValueError(f"count: must be a positive integer, got {a.count}")
        return sample_ics(a.count, a.r, a.seed, "sphere")
    if a.x0 is not None:
        return np.asarray(a.x0)
    if default_paper:
        return np.asarray(PAPER_X0)
    raise ValueError("count: give the training set as --r R --count N --seed S (or --ics FILE)")


def _add_ic_source(sp):
    sp.add_argument("--x0", type=float, nargs=5, metavar=("X", "Y", "Z1", "Z2", "Z3"),
                    help="one initial condition (default: the paper's 0 0 0 -1 1)")
    sp.add_argument("--ics", help="initial conditions, a .npy or .csv file of shape N x 5")
    sp.add_argument("--r", type=float, default=1.0, help="radius of the sampled sphere (default 1)")
    sp.add_argument("--count", type=int, help="this many initial conditions uniform on |x| = r")
    sp.add_argument("--seed", type=int, default=0, help="seed of the sampled set (default 0)")


def _cmd_grad(a):
    from ._gradient import NonFiniteMetric, gradient

    x0 = _initial_conditions(a)
    res = gradient(a.metric, _params(a), x0, tf=a.tf, dt=a.dt, mode=a.mode, check=a.check,
                   temperature=a.temperature)
    d = res.to_dict()
    if not res.finite:
        # no value, so no gradient: the JSON says so (nulls), the exit status and one line say why
        if a.json:
            print(json.dumps(d))
        raise NonFiniteMetric(f"{a.metric} is {'NaN' if np.isnan(res.value) else res.value} at this point, so it has no gradient: "
                              f"{res.nan_reason}")
    if a.json:
        print(json.dumps(d))
        return
    val = f"{d['value']:.10g}"
    print(f"{a.metric} = {val}" + (f"   ({d['nan_reason']})" if "nan_reason" in d else ""))
    for k, v in d["gradient"].items():
        line = f"  d/d{k:<3} = " + ("NaN" if v is None else f"{v: .8g}")
        if res.check:
            line += (f"   other mode {res.check['other_mode'][k]: .8g}"
                     f"   central difference {res.check['finite_difference'][k]: .8g}")
        print(line)
    if res.check:
        print(f"  max relative difference: other mode {res.check['max_rel_diff_other_mode']:.2e}, "
              f"finite differences {res.check['max_rel_diff_finite_difference']:.2e}")


def _cmd_tune(a):
    from ._ics import sample_ics
    from ._tune import tune

    x0 = _initial_conditions(a, default_paper=False)
    held = sample_ics(a.held_out, a.r, a.held_out_seed, "sphere") if a.held_out else None
    bound = a.peak_control_bound
    if bound is not None and bound != "initial":
        try:
            bound = float(bound)
        except ValueError:
            raise ValueError(f"peak_control_bound: a number or 'initial', got {bound!r}") from None

    def progress(i, h):
        if not a.json and not a.quiet:
            print(f"step {i:3d}: loss {h['loss']:.4g}  peak {h['peak']:.4g}  k_u={h['k_u']:.4g} "
                  f"k_v={h['k_v']:.4g} M={h['M']:.4g} T={h['T']:.4g}", file=sys.stderr)

    landscape = None
    if a.landscape:
        if not a.out:
            raise ValueError("landscape: needs --out DIR for the plot")
        import xarray as xr

        try:
            landscape = xr.open_zarr(a.landscape) if a.landscape.endswith(".zarr") else \
                xr.open_dataset(a.landscape)
        except (OSError, ValueError) as e:
            raise ValueError(f"landscape: cannot read {a.landscape!r} ({e})") from None
        if "hitting_time_max" not in landscape:
            raise ValueError(f"landscape: {a.landscape!r} is not an rsjax sweep output")
    res = tune(x0, _params(a), metric=a.metric, peak_control_bound=bound, steps=a.steps,
               learning_rate=a.lr, horizon=a.horizon, dt=a.dt, verify_tf=a.tf, held_out=held,
               progress=progress)
    d = res.to_dict()
    if a.out:
        d["figures"] = [_save_figure(a.out, "tuning_path.png",
                                     lambda ax: res.plot(landscape, ax=ax), figsize=(10, 4), ncols=2)]
    if a.json:
        print(json.dumps(d))
        return
    fmt = (lambda p: ", ".join(f"{k}={v:.4g}" for k, v in p.items()))
    print(f"initial: {fmt(d['initial'])}\nfinal:   {fmt(d['final'])}")
    print(f"worst hitting time (plain simulation, {d['config']['count']} training ICs): "
          f"{d['worst_hitting_time_initial']} s -> {d['worst_hitting_time_final']} s; peak control "
          f"{d['peak_control_initial']:.4g} -> {d['peak_control_final']:.4g}"
          + (f" (bound {d['peak_control_bound']:.4g})" if d["peak_control_bound"] else ""))
    if d["held_out"]:
        h = d["held_out"]
        print(f"held out ({int(h['count'])} fresh ICs): {h['worst_hitting_time_initial']} s -> "
              f"{h['worst_hitting_time_final']} s; peak control {h['peak_control_initial']:.4g} -> "
              f"{h['peak_control_final']:.4g}")


def _cmd_bench(a):
    from ._bench import bench, format_table

    report = bench(quick=a.quick, peers=not a.no_peers, yardstick=a.yardstick,
                   progress=None if a.json else (lambda m: print(m, file=sys.stderr)))
    if a.out:
        with open(a.out, "w") as f:
            json.dump(report, f, indent=2)
    print(json.dumps(report) if a.json else format_table(report))


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="rsjax", description="Batch analysis of the Lee-Lin rolling-sphere regulator.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    sp = sub.add_parser("paper", help="reproduce Section IV: hitting time, final state, Figures 1-3")
    sp.add_argument("--out", default="out/paper", help="directory for the figures (default out/paper)")
    sp.add_argument("--json", action="store_true", help="print one JSON object")
    sp.set_defaults(fn=_cmd_paper)

    sp = sub.add_parser("simulate", help="simulate the closed loop from given initial conditions")
    sp.add_argument("--x0", type=float, nargs=5, metavar=("X", "Y", "Z1", "Z2", "Z3"),
                    help="one initial condition (default: the paper's 0 0 0 -1 1)")
    sp.add_argument("--ics", help="initial conditions, a .npy or .csv file of shape N x 5")
    _add_params(sp)
    sp.add_argument("--tf", type=float, default=600.0, help="horizon in seconds (default 600)")
    _add_step(sp)
    sp.add_argument("--dtype", choices=["float64", "float32"], default="float64")
    sp.add_argument("--reference", choices=["paper", "smooth"], default="paper",
                    help="virtual trajectory: the paper's (5)-(8), or sin^3 pulses (C^2)")
    sp.add_argument("--json", action="store_true", help="print one JSON object with per-IC lists")
    sp.set_defaults(fn=_cmd_simulate)

    sp = sub.add_parser("floquet", help="Floquet multipliers of the linearised error system over one period")
    for flag, default, what in (("--ku", 3.0, "k_u"), ("--kv", 4.0, "k_v"), ("--M", 1.5, "M"), ("--T", 6.0, "T")):
        sp.add_argument(flag, type=float, nargs="+", default=[default],
                        help=f"{what}: one value or several (a grid is formed over all of them)")
    sp.add_argument("--json", action="store_true", help="print one JSON object")
    sp.set_defaults(fn=_cmd_floquet)

    sp = sub.add_parser("settle", help="T(eps, r) of Theorem 2 from below, by sampling and adversarial search")
    sp.add_argument("--eps", type=float, default=0.05, help="the ball to reach (default 0.05)")
    sp.add_argument("--r", type=float, default=1.0, help="radius of the initial-condition ball (default 1)")
    sp.add_argument("--samples", type=int, default=4096, help="simulations (default 4096)")
    sp.add_argument("--seed", type=int, default=0)
    sp.add_argument("--adversarial", action="store_true", help="also search for the worst initial condition")
    sp.add_argument("--measure", choices=["sphere", "ball", "mixed"], default="mixed",
                    help="what the samples are drawn from: uniform on |x| = r, uniform in |x| <= r, or "
                         "half of each (default mixed); the statistics are about this measure")
    sp.add_argument("--confidence", type=float, default=0.95,
                    help="confidence level of the intervals, the band and the exceedance bound (default 0.95)")
    sp.add_argument("--ku", type=float, default=3.0)
    sp.add_argument("--kv", type=float, default=4.0)
    sp.add_argument("--M", type=float, default=1.5)
    sp.add_argument("--T", type=float, default=6.0)
    sp.add_argument("--tf", type=float, default=600.0, help="horizon in seconds (default 600)")
    _add_step(sp)
    sp.add_argument("--json", action="store_true")
    sp.add_argument("--out", help="directory for the survival plot")
    sp.add_argument("--surface-eps", type=float, nargs="+", metavar="EPS",
                    help="with --surface-r: a T(eps, r) surface over these eps, Floquet prediction beside it")
    sp.add_argument("--surface-r", type=float, nargs="+", metavar="R", help="radii of the surface")
    sp.set_defaults(fn=_cmd_settle)

    sp = sub.add_parser("sweep", help="a landscape over grids of k_u, k_v, M, T from a TOML config")
    sp.add_argument("config", help="the TOML config (see sweeps/)")
    sp.add_argument("--out", help="output path, .nc or .zarr (overrides [output] path)")
    sp.add_argument("--json", action="store_true")
    sp.add_argument("--quiet", action="store_true", help="no progress bar or messages")
    sp.add_argument("--chunk-size", type=int, metavar="N",
                    help="trajectories per chunk, the unit written and resumed (default: [run] "
                         "chunk_size, else 4096)")
    sp.add_argument("--store", help="the resumable chunk store (default: beside the output, "
                                    "NAME.chunks.zarr)")
    sp.add_argument("--overwrite", action="store_true",
                    help="discard an existing chunk store (needed when the config changed)")
    sp.add_argument("--executor", choices=["local", "dask"], default="local",
                    help="local: this process; dask: Dask distributed workers")
    sp.add_argument("--scheduler", metavar="ADDRESS",
                    help="with --executor dask: a running Dask scheduler, e.g. tcp://host:8786")
    sp.add_argument("--workers", type=int, metavar="N",
                    help="with --executor dask and no --scheduler: local worker processes (default: cores)")
    sp.set_defaults(fn=_cmd_sweep)

    from ._metrics import METRICS
    from ._tune import TUNE_METRICS

    sp = sub.add_parser("grad", help="a convergence metric and its gradient over k_u, k_v, M, T")
    sp.add_argument("--metric", required=True,
                    help=f"one of {', '.join(METRICS)}, or a batch form mean_NAME, max_NAME, softmax_NAME")
    _add_ic_source(sp)
    _add_params(sp)
    sp.add_argument("--tf", type=float, default=600.0, help="horizon in seconds (default 600)")
    sp.add_argument("--dt", type=float, default=0.01, help="step in seconds (default 0.01)")
    sp.add_argument("--mode", choices=["reverse", "forward"], default="reverse")
    sp.add_argument("--temperature", type=float, default=1.0, help="soft-max temperature, seconds")
    sp.add_argument("--check", action="store_true",
                    help="also compute the other mode and central differences, and compare")
    sp.add_argument("--json", action="store_true", help="print one JSON object")
    sp.set_defaults(fn=_cmd_grad)

    sp = sub.add_parser("tune", help="tune k_u, k_v, M, T with optax; verified by plain simulation")
    sp.add_argument("--metric", default="softmax_settling_surrogate", choices=TUNE_METRICS)
    _add_ic_source(sp)
    _add_params(sp)
    sp.add_argument("--peak-control-bound", metavar="U",
                    help="bound on max(|u|, |v|): a number, or 'initial' for the starting point's own")
    sp.add_argument("--steps", type=int, default=60, help="optimiser steps (default 60)")
    sp.add_argument("--lr", type=float, default=0.1, help="Adam learning rate, in log-parameters")
    sp.add_argument("--horizon", type=float, default=150.0,
                    help="the optimiser's rollout horizon, s (the surrogate is continued past it)")
    sp.add_argument("--dt", type=float, default=0.02, help="the optimiser's step (default 0.02)")
    sp.add_argument("--tf", type=float, default=600.0, help="the verdict's simulation horizon")
    sp.add_argument("--held-out", type=int, default=64, help="fresh ICs to verify on (0: none)")
    sp.add_argument("--held-out-seed", type=int, default=12345)
    sp.add_argument("--out", help="directory for the tuning-path plot")
    sp.add_argument("--landscape", metavar="SWEEP",
                    help="a (M, T) or (k_u, k_v) sweep output (.nc/.zarr) to draw the path on")
    sp.add_argument("--quiet", action="store_true", help="no per-step progress")
    sp.add_argument("--json", action="store_true", help="print one JSON object")
    sp.set_defaults(fn=_cmd_tune)

    sp = sub.add_parser("bench", help="throughput of the standard case, beside diffrax, SciPy, Numba, C")
    sp.add_argument("--json", action="store_true", help="print one JSON object")
    sp.add_argument("--quick", action="store_true", help="a smaller case (N=1024, 60 s)")
    sp.add_argument("--no-peers", action="store_true", help="rsjax only")
    sp.add_argument("--yardstick", metavar="C_FILE",
                    help="also build and run a C yardstick source (e.g. ../shared/yardstick/rk4_yardstick.c)")
    sp.add_argument("--out", help="also write the JSON report to this file")
    sp.set_defaults(fn=_cmd_bench)
    return p


# API parameter names as the CLI spells them, for error messages
_FLAG_OF = {"k_u": "--ku", "k_v": "--kv", "M": "--M", "T": "--T", "eps": "--eps", "tf": "--tf",
            "dt": "--dt", "tol": "--tol", "near_miss_margin": "--near-miss-margin",
            "initial_state": "--x0", "r": "--r", "samples": "--samples", "metric": "--metric",
            "count": "--count", "steps": "--steps", "learning_rate": "--lr",
            "peak_control_bound": "--peak-control-bound", "temperature": "--temperature",
            "mode": "--mode", "horizon": "--horizon", "landscape": "--landscape",
            "measure": "--measure", "confidence": "--confidence"}


def main(argv=None) -> int:
    # the CLI only writes figure files: never open a window, whatever the user's default backend
    os.environ.setdefault("MPLBACKEND", "Agg")
    parser = build_parser()
    args = parser.parse_args(argv)
    from ._runtime import enable_compilation_cache, use_all_cores

    use_all_cores()
    if args.command != "bench":   # bench measures cold compiles in fresh processes
        enable_compilation_cache()
    from ._gradient import NonFiniteMetric

    try:
        args.fn(args)
    except NonFiniteMetric as e:   # computed, but no number came out: status 1, one line why
        sys.stderr.write(f"rsjax {args.command}: error: {str(e).splitlines()[0]}\n")
        return 1
    except ValueError as e:
        msg = str(e).splitlines()[0] if str(e) else "invalid input"
        name = msg.split(":", 1)[0]
        if name in _FLAG_OF:
            msg = f"{_FLAG_OF[name]} ({name}):" + msg.split(":", 1)[1]
        sys.stderr.write(f"rsjax {args.command}: error: {msg}\n")
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
