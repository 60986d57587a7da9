"""The ``rsjax`` argument parser. Flags are spelled as the API's parameters (``--k-u`` for k_u,
``--count``, ``--radius``, ``--learning-rate``); older spellings stay as aliases. Each flag means
one thing everywhere: ``--out FILE`` is the command's result (a dataset for .nc / .zarr, JSON for
.json), ``--plots DIR`` its figures, ``--format`` their file types. The parser converts text to
numbers; every check of a value is the API's (rsjax._checks). Here: the parser itself (its one-line
errors, did-you-mean), build_parser and the flags' names; each subcommand's flags are in
rsjax.cli._subcommands, the groups they share in rsjax.cli._flags."""

from __future__ import annotations

import argparse
import sys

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


def build_parser() -> argparse.ArgumentParser:
    """The parser: the top level, then one function per subcommand (in ``rsjax --help``'s order),
    each adding its own flags and the function rsjax.cli._commands runs for it."""
    from . import _commands as c
    from ._subcommands import SUBCOMMANDS

    p = Parser(prog="rsjax", description="Batch analysis of the Lee-Lin rolling-sphere regulator.")
    p.add_argument("--version", action="version", version=f"rsjax {__version__}")
    sub = p.add_subparsers(dest="command", parser_class=Parser, metavar="COMMAND")
    for add in SUBCOMMANDS:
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
