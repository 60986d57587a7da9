"""The flag groups several ``rsjax`` subcommands share (rsjax.cli._subcommands adds them): -q/-v and
--json, --plots and --format, --out, the parameters, the step (--dt or --tol), the horizon and the
initial conditions. Flags are spelled as the API's parameters; older spellings stay as aliases."""

from __future__ import annotations

from .._options import DT, TF, Options
from .._params import PAPER_VALUES
from .._plot._paper import FORMATS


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
