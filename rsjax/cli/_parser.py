# pyright: basic
"""The ``rsjax`` argument parser. Flags are spelled as the API's parameters (``--k-u`` for k_u,
``--count``, ``--radius``, ``--learning-rate``); older spellings stay as aliases. Each flag means
one thing everywhere: ``--out FILE`` is the command's result (a dataset for .nc / .zarr, JSON for
.json), ``--plots DIR`` its figures, ``--format`` their file types. The parser converts text to
numbers; every check of a value is the API's (rsjax._checks)."""

from __future__ import annotations

import argparse
import sys

from .._ics import KINDS, MEASURE
from .._options import DT, DTYPES, TF, TUNE_DT, TUNE_HORIZON, Options
from .._params import PAPER_VALUES
from .._plot._paper import FORMATS
from .._version import __version__


class Parser(argparse.ArgumentParser):
    def error(self, message):  # one line and where to find the usage, exit 2
        sys.stderr.write(f"{self.prog}: error: {did_you_mean(message)} (see {self.prog} --help)\n")
        raise SystemExit(2)

    def parse_args(self, args=None, namespace=None):
        """As argparse's, but an unknown flag is answered by the subcommand it was given to, in one
        line: the nearest of its own flags ("did you mean --eps?") and its own --help, not the top
        level's usage."""
        ns, extras = self.parse_known_args(args, namespace)
        if extras:
            sub = _subcommands(self).get(getattr(ns, "command", None), self)
            sub.error(unrecognized(sub, extras))
        return ns


def _subcommands(parser) -> dict:
    for action in parser._actions:  # argparse keeps subparsers as one action; no public accessor
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def did_you_mean(message: str) -> str:
    """argparse's "invalid choice: 'simulat' (choose from 'paper', 'simulate', ...)" with the
    nearest choice named first: "... (did you mean 'simulate'?)" (a subcommand, --measure, ...)."""
    import difflib
    import re

    m = re.search(r"invalid choice: '([^']*)' \(choose from (.*)\)$", message)
    if not m:
        return message
    choices = [c.strip().strip("'") for c in m.group(2).split(",")]  # quoted before Python 3.12.8
    near = difflib.get_close_matches(m.group(1), choices, n=1, cutoff=0.6)
    return f"{message} (did you mean {near[0]!r}?)" if near else message


def unrecognized(parser, extras) -> str:
    """ "unrecognized arguments: --epss 0.05 (did you mean --eps?)": the closest flag of ``parser``
    to each unknown one (by difflib's ratio, as Python 3.14's argparse suggests choices)."""
    import difflib

    flags = [s for a in parser._actions for s in a.option_strings if s.startswith("--")]
    hints = []
    for x in extras:
        if x.startswith("-"):
            flag = x.split("=", 1)[0]
            dashed = "--" + flag.lstrip("-").replace("_", "-")  # --k_u: the API's name, as a flag
            near = [dashed] if dashed in flags else difflib.get_close_matches(flag, flags, n=1, cutoff=0.8)
            if near:
                hints.append(f"{flag}: did you mean {near[0]}?")
    return f"unrecognized arguments: {' '.join(extras)}" + (f" ({'; '.join(hints)})" if hints else "")


# what each subcommand's --help says first (its one-line help is the list's entry in ``rsjax --help``)
DESCRIPTIONS = {
    "paper": "Reproduce Section IV of Lee and Lin: the closed loop (1) + (16)-(17) from (0, 0, 0, -1, 1) "
    "with the values (18), its hitting time, final state and peak controls, and Figures 1-3 "
    "(the controls as applied: zero once |x^| < eps).",
    "simulate": "Simulate the closed loop from initial conditions (--x0, --ics FILE or --count N) at one "
    "parameter setting, or at the product of several values (--k-u 2 3): per trajectory the "
    "hitting time of the eps-ball, each text line naming its point.",
    "floquet": "Floquet multipliers, spectral radius rho and e-folding time of the tracking error's "
    "linearisation about the virtual trajectory (Theorem 1's local rate), over the product "
    "of the given values. eps is not used.",
    "settle": "Estimate T(eps, r) of Theorem 2 from below: the largest hitting time found over draws "
    "from a measure on |x^(0)| <= r (optionally with an adversarial search), with quantile "
    "intervals, the exceedance bound and a LSODA check of the worst case; or a surface over "
    "--surface-eps x --surface-r.",
    "sweep": "Run a landscape over grids of (k_u, k_v, M, T) from a TOML config (schema: the docs' "
    "sweep configuration page), resumable from its chunk store; --count and --set shrink or "
    "change a shipped config without editing it.",
    "grad": "A differentiable convergence metric and its gradient over (k_u, k_v, M, T) by JAX "
    "autodiff, optionally checked against the other mode and central differences.",
    "tune": "Tune (k_u, k_v, M, T) with Adam on a differentiable surrogate, under an optional bound on "
    "the peak control, and judge the result by plain simulation on training and held-out ICs.",
    "bench": "Throughput of the standard case (trajectories per second) beside diffrax, SciPy, Numba "
    "and a C yardstick (rsjax's own RK4 loop, built with the system's C compiler where there is "
    "one); --list names the rows, --only runs some of them.",
}


def _common(p):
    """-q/-v, --json and --format on every subcommand."""
    g = p.add_mutually_exclusive_group()
    g.add_argument("-q", "--quiet", action="store_true", help="only errors on stderr, no progress")
    g.add_argument("-v", "--verbose", action="store_true", help="also debug messages on stderr")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def _plots(p, what, default=None):
    p.add_argument(
        "--plots",
        metavar="DIR",
        default=default,
        help=f"directory for {what}" + (f" (default {default})" if default else ""),
    )
    p.add_argument(
        "--format",
        nargs="+",
        default=["png"],
        choices=FORMATS,
        metavar="EXT",
        help="figure file types: png, pdf, svg (default png)",
    )


def _out(p, kinds=(".nc", ".zarr", ".json")):
    p.add_argument(
        "--out", metavar="FILE", help=f"write the result to FILE ({', '.join(kinds)}, by its suffix)"
    )
    p.set_defaults(out_kinds=kinds)


def _params(p, many=False, with_eps=True):
    """--k-u --k-v --M --T (--eps): one value each, or several with ``many`` (their product)."""
    kw = dict(type=float, nargs="+") if many else dict(type=float)
    for flags, name in (
        (("--k-u", "--ku"), "k_u"),
        (("--k-v", "--kv"), "k_v"),
        (("--M",), "M"),
        (("--T",), "T"),
    ):
        default = [PAPER_VALUES[name]] if many else PAPER_VALUES[name]
        what = {
            "k_u": "gain k_u",
            "k_v": "gain k_v",
            "M": "reference amplitude M",
            "T": "reference period T [s]",
        }[name]
        p.add_argument(
            *flags,
            dest=name,
            default=default,
            **kw,
            help=f"{what} (default {PAPER_VALUES[name]:g})"
            + ("; several values run their product" if many else ""),
        )
    if with_eps:
        p.add_argument(
            "--eps",
            type=float,
            default=PAPER_VALUES["eps"],
            help=f"radius of the ball to reach (default {PAPER_VALUES['eps']:g})",
        )


def _step(p):
    """--dt or --tol (argparse refuses both, exit 2), and --near-miss-margin."""
    g = p.add_mutually_exclusive_group()
    g.add_argument("--dt", type=float, default=None, help=f"step in seconds (default {DT:g})")
    g.add_argument(
        "--tol",
        type=float,
        metavar="SECONDS",
        help="instead of --dt: each trajectory takes its own adaptive steps so that its hitting "
        "time is within SECONDS, certified by a second, coarser run (else it is flagged near miss)",
    )
    p.add_argument(
        "--near-miss-margin",
        type=float,
        default=Options.near_miss_margin,
        metavar="DELTA",
        help="flag a hitting time whose entry or earlier approach is within DELTA * eps of "
        f"eps (default {Options.near_miss_margin:g})",
    )


def _tf(p, default=TF, what="horizon in seconds"):
    p.add_argument("--tf", type=float, default=default, help=f"{what} (default {default:g})")


def _ic_source(p, default="the paper's 0 0 0 -1 1"):
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--x0",
        type=float,
        nargs=5,
        metavar=("X", "Y", "Z1", "Z2", "Z3"),
        help=f"one initial condition (default: {default})",
    )
    g.add_argument("--ics", metavar="FILE", help="initial conditions, a .npy or .csv file of shape N x 5")
    g.add_argument("--count", type=int, help="this many initial conditions drawn uniform on |x^| = radius")
    p.add_argument(
        "--radius",
        "--r",
        dest="radius",
        type=float,
        default=1.0,
        help="radius of the sampled sphere (default 1)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the sampled set (default 0)")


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


def build_parser() -> argparse.ArgumentParser:
    """The parser: the top level, then one function per subcommand (in ``rsjax --help``'s order),
    each adding its own flags and the function rsjax.cli._commands runs for it."""
    from . import _commands as c

    p = Parser(prog="rsjax", description="Batch analysis of the Lee-Lin rolling-sphere regulator.")
    p.add_argument("--version", action="version", version=f"rsjax {__version__}")
    sub = p.add_subparsers(dest="command", parser_class=Parser, metavar="COMMAND")
    for add in (_paper, _simulate, _floquet, _settle, _sweep, _grad, _tune, _bench):
        add(sub, c)
    for name, sp in _subcommands(p).items():
        sp.description = DESCRIPTIONS[name]
    return p


# the older spellings each flag still answers to
ALIASES = {
    "--k-u": ("--ku",),
    "--k-v": ("--kv",),
    "--radius": ("--r",),
    "--count": ("--samples",),
    "--learning-rate": ("--lr",),
}

# API parameter names as the CLI spells them, for error messages
FLAG_OF = {
    "k_u": "--k-u",
    "k_v": "--k-v",
    "M": "--M",
    "T": "--T",
    "eps": "--eps",
    "tf": "--tf",
    "dt": "--dt",
    "tol": "--tol",
    "near_miss_margin": "--near-miss-margin",
    "initial_state": "--x0",
    "r": "--radius",
    "radius": "--radius",
    "samples": "--count",
    "count": "--count",
    "seed": "--seed",
    "metric": "--metric",
    "steps": "--steps",
    "learning_rate": "--learning-rate",
    "peak_control_bound": "--peak-control-bound",
    "temperature": "--temperature",
    "mode": "--mode",
    "horizon": "--horizon",
    "landscape": "--landscape",
    "measure": "--measure",
    "confidence": "--confidence",
    "held_out": "--held-out",
    "chunk_size": "--chunk-size",
    "workers": "--workers",
    "scheduler": "--scheduler",
    "output": "--out",
    "out": "--out",
    "plots": "--plots",
    "store": "--store",
    "ics": "--ics",
    "dtype": "--dtype",
    "set": "--set",
    "only": "--only",
    "yardstick": "--yardstick",
}
