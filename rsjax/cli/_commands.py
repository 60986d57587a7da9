"""One function per subcommand: turn the parsed flags into one API call, then hand the result to
its formatter (rsjax.cli._format) and the shared writers (--out, --plots). No value is checked
here: the API checks them all, and rsjax.cli.main maps its errors to the flags."""

from __future__ import annotations

import logging
import os

import numpy as np

from .. import _checks
from . import _format as fmt
from ._output import emit, save_figures, write_result

log = logging.getLogger("rsjax")


def _params(a):
    from .._params import Params

    return Params(k_u=a.k_u, k_v=a.k_v, M=a.M, T=a.T, eps=getattr(a, "eps", 0.05))


def _initial_conditions(a, default_paper=True):
    """--x0 | --ics FILE | --count N (--radius R --seed S): argparse allows one of them."""
    from .._ics import load_ics, sample_ics
    from .._params import PAPER_X0

    if a.ics is not None:
        return load_ics(a.ics)
    if a.count is not None:
        _checks.trajectory_count("count", a.count)  # before sampling: a huge count is one line
        return sample_ics(a.count, a.radius, a.seed, "sphere")
    if a.x0 is not None:
        return np.asarray(a.x0)
    if default_paper:
        return np.asarray(PAPER_X0)
    raise ValueError("count: give the training set as --count N (with --radius, --seed) or --ics FILE")


def paper(a):
    from ._paper import reproduce

    res = reproduce(out_dir=a.plots, formats=a.format)
    write_result(a.out, res)
    emit(a, res, fmt.paper(res))


def simulate(a):
    from .._params import Params
    from .._simulate import Options, plan_simulation

    x0 = _initial_conditions(a)
    lists = [np.asarray(v, dtype=float) for v in (a.k_u, a.k_v, a.M, a.T)]
    grid = all(v.size == 1 for v in lists)
    if grid:  # one setting: the batch is the initial conditions alone
        p = Params(*(v[0] for v in lists), eps=a.eps)
    else:  # several values: their product, beside every initial condition
        p = Params(*np.meshgrid(*lists, indexing="ij"), eps=a.eps)
    plan = plan_simulation(
        x0,
        p,
        tf=a.tf,
        dt=a.dt,
        tol=a.tol,
        reference=a.reference,
        product=not grid,
        options=Options(dtype=a.dtype, near_miss_margin=a.near_miss_margin),
    )
    if a.dry_run:
        emit(a, plan.to_dict(), fmt.plan(plan))
        return
    log.info(
        "simulating %d initial condition%s x %d parameter setting%s",
        len(np.atleast_2d(x0)),
        "s" if np.ndim(x0) > 1 and len(x0) > 1 else "",
        int(np.prod([v.size for v in lists])),
        "" if grid else "s",
    )
    sol = plan.run(progress=not a.quiet)  # the counts are the text's first line: not logged too
    d = sol.to_dict()
    dims = None
    if not grid:
        dims = ("ic",) * (x0.ndim - 1) + ("k_u", "k_v", "M", "T")
    if a.out:
        write_result(a.out, sol.to_xarray(dims=dims) if a.out.endswith((".nc", ".zarr")) else d)
    if a.plots:
        d["figures"] = [
            path
            for kind in ("state", "norm", "controls", "path")
            for path in save_figures(
                a.plots, f"simulate_{kind}", lambda ax, k=kind: sol.plot(k, ax=ax), a.format
            )
        ]
    emit(a, d, fmt.simulate(sol))


def floquet(a):
    from .._floquet import floquet as run
    from .._params import PAPER_VALUES, Params

    grid = np.meshgrid(*(np.asarray(v, float) for v in (a.k_u, a.k_v, a.M, a.T)), indexing="ij")
    f = run(Params(*grid, eps=PAPER_VALUES["eps"]))  # not used by the linearisation; reported as is
    d = f.to_dict()
    d["grid"] = {"k_u": list(a.k_u), "k_v": list(a.k_v), "M": list(a.M), "T": list(a.T)}
    if a.out:
        write_result(
            a.out, f.to_xarray(dims=("k_u", "k_v", "M", "T")) if a.out.endswith((".nc", ".zarr")) else d
        )
    if a.plots:
        d["figures"] = save_figures(a.plots, "floquet_multipliers", f.plot, a.format, figsize=(5, 5))
    emit(a, d, fmt.floquet(f))


def settle(a):
    from .._settle import settle as run
    from .._simulate import Options
    from .._surface import settle_surface

    opts = Options(records=False, near_miss_margin=a.near_miss_margin)
    if a.surface_eps or a.surface_r:
        # named as typed, and before the Floquet rates are computed
        for flag, values in (("--surface-eps", a.surface_eps), ("--surface-r", a.surface_r)):
            if values:
                _checks.positive(flag, values)
        surf = settle_surface(
            a.surface_eps or [a.eps],
            a.surface_r or [a.radius],
            count=a.count,
            seed=a.seed,
            measure=a.measure,
            params=_params(a),
            tf=a.tf,
            dt=a.dt,
            tol=a.tol,
            options=opts,
        )
        d = surf.to_dict()
        if a.out:
            write_result(a.out, surf.to_xarray() if a.out.endswith((".nc", ".zarr")) else d)
        if a.plots:
            d["figures"] = save_figures(a.plots, "settle_surface", surf.plot, a.format)
        emit(a, d, fmt.settle_surface(surf))
        return
    res = run(
        a.eps,
        a.radius,
        count=a.count,
        seed=a.seed,
        params=_params(a),
        tf=a.tf,
        dt=a.dt,
        tol=a.tol,
        adversarial=a.adversarial,
        measure=a.measure,
        confidence=a.confidence,
        options=opts,
        progress=not a.quiet,
    )
    d = res.to_dict()
    if a.out:
        write_result(a.out, res.to_xarray() if a.out.endswith((".nc", ".zarr")) else d)
    if a.plots:
        d["figures"] = save_figures(a.plots, "survival", res.plot, a.format)
    emit(a, d, fmt.settle(res))


def _where(a) -> str:
    """Where a sweep's chunks run, as its start line names it."""
    if a.executor == "local":
        return "this process"
    if a.scheduler:
        return a.scheduler
    return f"{a.workers} local Dask workers" if a.workers else "local Dask workers, one per core"


def sweep(a):
    from .._landscape import Landscape, configure
    from .._sweep import describe_plan, plan_sweep, run_sweep
    from .._sweep._store import default_store_path

    cfg = configure(a.config, a.set, a.count)  # --set KEY=VALUE and --count shrink a shipped sweep
    if a.out:
        cfg = cfg.replace(output={"path": a.out})
    path = cfg["output"]["path"]
    store = a.store or default_store_path(path)
    if a.dry_run:  # the plan alone: it samples no initial condition and compiles nothing
        plan = plan_sweep(
            cfg,
            a.chunk_size,
            executor=a.executor,
            scheduler=a.scheduler,
            workers=a.workers,
            store=store,
            output=path,
        )
        emit(a, {"plan": plan, "output": path, "store": store}, describe_plan(plan).splitlines())
        return
    where = _where(a)
    # said once every check has passed and the store is open: a refusal is one line, not two
    ds = run_sweep(
        cfg,
        output=path,
        store=store,
        chunk_size=a.chunk_size,
        executor=a.executor,
        scheduler=a.scheduler,
        workers=a.workers,
        overwrite=a.overwrite,
        progress=not a.quiet,
        log=log.info,
        on_start=lambda plan: log.info(
            "sweep: %d grid points x %d initial conditions = %d trajectories on %s -> %s (chunk store %s)",
            plan["grid_points"],
            plan["initial_conditions"],
            plan["trajectories"],
            where,
            path,
            store,
        ),
    )
    land = Landscape.from_dataset(ds, cfg["run"].get("peak_control_bound"))
    plots = a.plots or os.path.splitext(path)[0] + "_plots"
    figs = land.plot(plots, formats=a.format)
    out = {
        "output": path,
        "store": store,
        "figures": figs,
        "best": land.best,
        "elapsed_s": ds.attrs["elapsed_s"],
    }
    emit(a, out, fmt.sweep(land, path))


def grad(a):
    from .._gradient import NonFiniteMetric, gradient

    res = gradient(
        a.metric,
        _params(a),
        _initial_conditions(a),
        tf=a.tf,
        dt=a.dt,
        mode=a.mode,
        check=a.check,
        temperature=a.temperature,
    )
    d = res.to_dict()
    write_result(a.out, d)
    if not res.finite:
        # no value, so no gradient: the JSON says so (nulls), the exit status and one line say why
        if a.json:
            emit(a, d, [])
        raise NonFiniteMetric(
            f"{a.metric} is {'NaN' if np.isnan(res.value) else res.value} at this "
            f"point, so it has no gradient: {res.nan_reason}",
            res.nan_reason or "",
            res.suggestion,
        )
    emit(a, d, fmt.grad(res))


def tune(a):
    from .._ics import sample_ics
    from .._tune import tune as run

    x0 = _initial_conditions(a, default_paper=False)
    _checks.integer("held_out", a.held_out, minimum=0)  # its own flag, not --count
    if a.held_out:
        _checks.trajectory_count("held_out", a.held_out)
    held = sample_ics(a.held_out, a.radius, a.held_out_seed, "sphere") if a.held_out else None
    bound = a.peak_control_bound
    if bound is not None and bound != "initial":
        try:
            bound = float(bound)
        except ValueError:
            raise ValueError(f"peak_control_bound: a number or 'initial', got {bound!r}") from None

    def progress(i, h):
        log.info(
            "step %3d: loss %.4g  peak %.4g  k_u=%.4g k_v=%.4g M=%.4g T=%.4g",
            i,
            h["loss"],
            h["peak"],
            h["k_u"],
            h["k_v"],
            h["M"],
            h["T"],
        )

    landscape = None
    if a.landscape:
        from .._plot._tune import landscape_plane
        from .._sweep import open_dataset

        landscape = open_dataset(a.landscape, "landscape")
        landscape_plane(landscape)
        if not a.plots:
            raise ValueError("landscape: is drawn under the tuning path; give --plots DIR too")
    res = run(
        x0,
        _params(a),
        metric=a.metric,
        peak_control_bound=bound,
        steps=a.steps,
        learning_rate=a.learning_rate,
        horizon=a.horizon,
        dt=a.dt,
        verify_tf=a.tf,
        held_out=held,
        progress=progress,
    )
    d = res.to_dict()
    write_result(a.out, d)
    if a.plots:
        d["figures"] = save_figures(
            a.plots, "tuning_path", lambda ax: res.plot(landscape, ax=ax), a.format, figsize=(10, 4), ncols=2
        )
    emit(a, d, fmt.tune(res))


def bench(a):
    from .._bench import bench as run
    from .._bench import format_table, list_rows

    if a.list:
        rows = list_rows(a.quick)
        emit(a, {"rows": [line.split()[0] for line in rows]}, rows)
        return
    report = run(quick=a.quick, peers=not a.no_peers, yardstick=a.yardstick, progress=log.info, only=a.only)
    write_result(a.out, report)
    emit(a, report, [format_table(report)])
