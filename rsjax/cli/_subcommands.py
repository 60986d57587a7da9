"""One function per ``rsjax`` subcommand, in ``rsjax --help``'s order: each adds its parser, its own
flags and the shared groups (rsjax.cli._flags), and names the function rsjax.cli._commands runs
for it. The parser converts text to numbers; every check of a value is the API's (rsjax._checks)."""

from __future__ import annotations

from .._ics import KINDS, MEASURE
from .._options import DT, DTYPES, TUNE_DT, TUNE_HORIZON, Options
from ._flags import _common, _ic_source, _out, _params, _plots, _step, _tf


def _paper(sub, c) -> None:
    sp = sub.add_parser("paper", help="reproduce Section IV: hitting time, final state, Figures 1-3")
    _plots(sp, "Figures 1-3", default="out/paper")
    _out(sp, (".json",))
    _common(sp)
    sp.set_defaults(fn=c.paper)


def _simulate(sub, c) -> None:
    sp = sub.add_parser("simulate", help="simulate the closed loop from given initial conditions")
    _ic_source(sp)
    _params(sp, many=True)
    _tf(sp)
    _step(sp)
    sp.add_argument("--dtype", choices=DTYPES, default=Options.dtype)
    sp.add_argument(
        "--reference",
        choices=["paper", "smooth"],
        default="paper",
        help="virtual trajectory: the paper's (5)-(8), or sin^3 pulses (C^2)",
    )
    sp.add_argument(
        "--dry-run",
        action="store_true",
        help="check the input and print the plan (steps, memory, device calls); run nothing",
    )
    _out(sp)
    _plots(sp, "the trajectory figures (batches of at most 16 trajectories)")
    _common(sp)
    sp.set_defaults(fn=c.simulate)


def _floquet(sub, c) -> None:
    sp = sub.add_parser("floquet", help="Floquet multipliers of the linearised error system over one period")
    _params(sp, many=True, with_eps=False)
    _out(sp)
    _plots(sp, "the multipliers' figure")
    _common(sp)
    sp.set_defaults(fn=c.floquet)


def _settle(sub, c) -> None:
    sp = sub.add_parser(
        "settle", help="T(eps, r) of Theorem 2 from below, by sampling and adversarial search"
    )
    sp.add_argument(
        "--radius",
        "--r",
        dest="radius",
        type=float,
        default=1.0,
        help="radius r of the initial-condition set (default 1)",
    )
    sp.add_argument(
        "--count",
        "--samples",
        dest="count",
        type=int,
        default=4096,
        help="initial conditions drawn (default 4096)",
    )
    sp.add_argument("--seed", type=int, default=0, help="seed of the draws (default 0)")
    sp.add_argument("--adversarial", action="store_true", help="also search for the worst initial condition")
    sp.add_argument(
        "--measure",
        choices=list(KINDS),
        default=MEASURE,
        help="what the draws are from: uniform on |x| = r, uniform in |x| <= r, or "
        f"half of each (default {MEASURE}); the statistics are about this measure",
    )
    sp.add_argument(
        "--confidence",
        type=float,
        default=0.95,
        help="confidence level of the intervals, the band and the exceedance bound (default 0.95)",
    )
    _params(sp)
    _tf(sp)
    _step(sp)
    sp.add_argument(
        "--surface-eps",
        type=float,
        nargs="+",
        metavar="EPS",
        help="with --surface-r: a T(eps, r) surface over these eps, Floquet prediction beside it",
    )
    sp.add_argument("--surface-r", type=float, nargs="+", metavar="R", help="radii of the surface")
    _out(sp)
    _plots(sp, "the survival (or surface) figure")
    _common(sp)
    sp.set_defaults(fn=c.settle)


def _sweep(sub, c) -> None:
    sp = sub.add_parser("sweep", help="a landscape over grids of k_u, k_v, M, T from a TOML config")
    sp.add_argument("config", help="the TOML config (see sweeps/)")
    sp.add_argument("--out", metavar="FILE", help="the landscape, .nc or .zarr (overrides [output] path)")
    sp.set_defaults(out_kinds=(".nc", ".zarr"))
    _plots(sp, "the landscape figures (default: beside the output, NAME_plots)")
    sp.add_argument(
        "--count",
        type=int,
        metavar="N",
        help="initial conditions (overrides [initial_conditions] count): a smaller run of a shipped sweep",
    )
    sp.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one config key, VALUE as TOML: grid.k_u.num=4, grid.M=[1.5, 3], "
        "run.tf=300 (repeatable)",
    )
    sp.add_argument(
        "--chunk-size",
        type=int,
        metavar="N",
        help="trajectories per chunk, the unit written and resumed (default: [run] chunk_size, else 4096)",
    )
    sp.add_argument(
        "--store", help="the resumable chunk store (default: beside the output, NAME.chunks.zarr)"
    )
    sp.add_argument(
        "--overwrite",
        action="store_true",
        help="discard an existing chunk store (needed when the config changed)",
    )
    sp.add_argument(
        "--dry-run",
        action="store_true",
        help="print the plan (trajectories, chunks, steps, memory, output and store size) "
        "and exit; what a run would refuse exits 2 the same way",
    )
    sp.add_argument(
        "--executor",
        choices=["local", "dask"],
        default="local",
        help="local: this process; dask: Dask distributed workers",
    )
    sp.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="with --executor dask: a running Dask scheduler, e.g. tcp://host:8786",
    )
    sp.add_argument(
        "--workers",
        type=int,
        metavar="N",
        help="with --executor dask and no --scheduler: local worker processes (default: cores)",
    )
    _common(sp)
    sp.set_defaults(fn=c.sweep)


def _grad(sub, c) -> None:
    from .._metrics import METRICS

    sp = sub.add_parser("grad", help="a convergence metric and its gradient over k_u, k_v, M, T")
    sp.add_argument(
        "--metric",
        required=True,
        help=f"one of {', '.join(METRICS)}, or a batch form mean_NAME, max_NAME, softmax_NAME",
    )
    _ic_source(sp)
    _params(sp)
    _tf(sp)
    sp.add_argument("--dt", type=float, default=DT, help=f"step in seconds (default {DT:g})")
    sp.add_argument("--mode", choices=["reverse", "forward"], default="reverse")
    sp.add_argument("--temperature", type=float, default=1.0, help="soft-max temperature, seconds")
    sp.add_argument(
        "--check",
        action="store_true",
        help="also compute the other mode and central differences, and compare",
    )
    _out(sp, (".json",))
    _common(sp)
    sp.set_defaults(fn=c.grad)


def _tune(sub, c) -> None:
    from .._tune import TUNE_METRICS

    sp = sub.add_parser("tune", help="tune k_u, k_v, M, T with optax; verified by plain simulation")
    sp.add_argument("--metric", default="softmax_settling_surrogate", choices=TUNE_METRICS)
    _ic_source(sp, default="none: give --count (with --radius, --seed) or --ics")
    _params(sp)
    sp.add_argument(
        "--peak-control-bound",
        metavar="U",
        help="bound on max(|u|, |v|): a number, or 'initial' for the starting point's own",
    )
    sp.add_argument("--steps", type=int, default=60, help="optimiser steps (default 60)")
    sp.add_argument(
        "--learning-rate",
        "--lr",
        dest="learning_rate",
        type=float,
        default=0.1,
        help="Adam learning rate, in log-parameters (default 0.1)",
    )
    sp.add_argument(
        "--horizon",
        type=float,
        default=TUNE_HORIZON,
        help="the optimiser's rollout horizon, s (the surrogate is continued past it)",
    )
    sp.add_argument("--dt", type=float, default=TUNE_DT, help=f"the optimiser's step (default {TUNE_DT:g})")
    _tf(sp, what="the verdict's simulation horizon")
    sp.add_argument("--held-out", type=int, default=64, help="fresh ICs to verify on (0: none)")
    sp.add_argument("--held-out-seed", type=int, default=12345)
    sp.add_argument(
        "--landscape",
        metavar="SWEEP",
        help="a (M, T) or (k_u, k_v) sweep output (.nc/.zarr) to draw the path on",
    )
    _out(sp, (".json",))
    _plots(sp, "the tuning-path figure")
    _common(sp)
    sp.set_defaults(fn=c.tune)


def _bench(sub, c) -> None:
    sp = sub.add_parser("bench", help="throughput of the standard case, beside diffrax, SciPy, Numba, C")
    sp.add_argument("--quick", action="store_true", help="a smaller case (N=1024, 60 s)")
    sp.add_argument(
        "--no-peers", action="store_true", help="rsjax and the C yardstick only (no diffrax, SciPy, Numba)"
    )
    sp.add_argument(
        "--list", action="store_true", help="name every row (and why one cannot run here); run nothing"
    )
    sp.add_argument(
        "--only",
        metavar="ROW[,ROW]",
        type=lambda text: [name.strip() for name in text.split(",") if name.strip()],
        help="run these rows (names as --list gives them), with rsjax-float64 and the C yardstick "
        "that their ratios are to",
    )
    sp.add_argument(
        "--yardstick",
        metavar="C_FILE",
        help="build and run this C yardstick source instead of rsjax's own (rsjax/_bench/rk4.c, built "
        "with the system compiler; skipped where there is none)",
    )
    _out(sp, (".json",))
    _common(sp)
    sp.set_defaults(fn=c.bench)


SUBCOMMANDS = (_paper, _simulate, _floquet, _settle, _sweep, _grad, _tune, _bench)
