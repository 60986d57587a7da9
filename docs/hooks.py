"""mkdocs hooks: the pages that are generated at build time, so that none can go stale.

- The CLI page, from ``rsjax.cli.build_parser()`` (below).
- The performance page, from ``benchmarks/standard.json``: ``docs/performance.md`` holds the markers
  ``<!-- rsjax-bench-table -->`` and ``<!-- rsjax-bench-figure -->`` and, in its prose, fields of the
  JSON as ``{{bench NAME FIELD FORMAT}}`` (e.g. ``{{bench rsjax-float64 ratio_to_c_yardstick .2f}}``),
  ``{{case FIELD FORMAT}}`` and ``{{machine FIELD}}``: every number on the page is the JSON's.
- The notebook studies, ``notebooks/*.py``, executed (docs/notebooks.py, cached and shared with the
  test suite) and rendered as pages ``notebooks/NAME.md`` with their outputs and figures.

``docs/cli.md`` holds the marker ``<!-- rsjax-cli-help -->``; it is replaced by ``rsjax --help`` and
``rsjax COMMAND --help`` for every subcommand the parser has, in the parser's order, so the page can
never go stale (a new subcommand or flag appears on the next build). Help is formatted at a fixed
width, so the page does not depend on the terminal that runs ``mkdocs build``.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys

MARKER = "<!-- rsjax-cli-help -->"
WIDTH = 100

_ROOT = pathlib.Path(__file__).resolve().parent.parent


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:  # argparse keeps subparsers as one action; no public accessor
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _formatted(parser: argparse.ArgumentParser) -> str:
    old = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = str(WIDTH)  # argparse's HelpFormatter reads the width from here
    try:
        return parser.format_help().rstrip()
    finally:
        if old is None:
            del os.environ["COLUMNS"]
        else:
            os.environ["COLUMNS"] = old


def _summaries(parser: argparse.ArgumentParser) -> dict[str, str]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return {a.dest: a.help or "" for a in action._choices_actions}
    return {}


def cli_markdown() -> str:
    """The generated part of the CLI page (Markdown)."""
    if str(_ROOT) not in sys.path:
        sys.path.insert(0, str(_ROOT))
    from rsjax.cli import build_parser

    parser = build_parser()
    subs = _subcommands(parser)
    summaries = _summaries(parser)
    out = ["| command | what it does |", "|---|---|"]
    out += [f"| [`rsjax {name}`](#rsjax-{name}) | {summaries.get(name, '')} |" for name in subs]
    out += ["", "## `rsjax`", "", "```text", _formatted(parser), "```", ""]
    for name, sub in subs.items():
        out += [f"## `rsjax {name}` {{#rsjax-{name}}}", ""]
        if summaries.get(name):
            out += [summaries[name][0].upper() + summaries[name][1:] + ".", ""]
        out += ["```text", _formatted(sub), "```", ""]
    return "\n".join(out)


# ---- the performance page, from benchmarks/standard.json ------------------------------------

BENCH = _ROOT / "benchmarks" / "standard.json"
TABLE_MARKER = "<!-- rsjax-bench-table -->"
FIGURE_MARKER = "<!-- rsjax-bench-figure -->"


def _bench() -> dict:
    import json

    return json.loads(BENCH.read_text())


def bench_table(report: dict) -> str:
    """The table of every row of the report, in the JSON's order."""
    out = [
        "| what | N | traj-steps/s | vs rsjax-float64 | vs C yardstick | compile s | peak RSS MB | "
        "max abs hit diff s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in report["results"]:
        if "error" in r:
            out.append(f"| {r['name']} | {r.get('n', '-')} | error: {r['error'][:60]} | | | | | |")
            continue
        d = r.get("max_abs_hit_diff_s")
        c = r.get("ratio_to_c_yardstick", 1.0 if r["name"] == "c-yardstick" else None)
        out.append(
            f"| {r['name']} | {r['n']} | {r['traj_steps_per_s']:.3g} | "
            f"{r.get('ratio_to_rsjax_float64', float('nan')):.3g} | "
            + ("-" if c is None else f"{c:.3g}")
            + f" | {r['compile_s']:.1f} | "
            f"{r['peak_rss_mb']:.0f} | " + ("-" if d is None else f"{d:.1e}") + " |"
        )
    return "\n".join(out)


def bench_figure(report: dict) -> str:
    """The throughput of each row as a dot on a log axis (a bar's length means nothing on a log
    scale), its value beside it, as inline SVG: drawn from the JSON at every build."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [
        r
        for r in report["results"]
        if "error" not in r and r["name"] not in ("early-exit-90-10", "stiff-cost-8x8-gains")
    ]  # those two price a batch, not the case
    fig, ax = plt.subplots(figsize=(7, 0.32 * len(rows) + 1.2))
    names = [r["name"] + ("" if r["n"] == report["case"]["n"] else f" (N={r['n']})") for r in rows][::-1]
    rates = [r["traj_steps_per_s"] for r in rows][::-1]
    colors = ["tab:blue" if n.startswith("rsjax") else "tab:gray" for n in names]
    ax.hlines(names, min(rates) / 3, rates, color="0.85", lw=1)
    ax.scatter(rates, names, c=colors, zorder=3)
    for r, nm in zip(rates, names):
        ax.text(r * 1.25, nm, f"{r:.3g}", va="center", fontsize=7)
    ax.set_xscale("log")
    ax.set_xlim(min(rates) / 3, max(rates) * 6)
    ax.set_xlabel("trajectory-steps per second [s-1] (log scale; higher is faster)")
    ax.set_title(
        f"Standard case, N={report['case']['n']}, tf={report['case']['tf']:g} s, "
        f"dt={report['case']['dt']:g} s; {report['machine'].get('cpu', '')}, "
        f"{report['machine'].get('cores', '?')} cores",
        fontsize=9,
    )
    ax.grid(True, axis="x", alpha=0.3)
    ax.tick_params(axis="y", labelsize=8)
    return _svg(fig)


def _svg(fig) -> str:
    """The figure laid out and written as inline SVG (closed afterwards), as one raw HTML block.

    Python-Markdown knows no <svg> block, so an SVG on its own made a paragraph: every line that
    ended in two spaces got a <br />, and a <p> came in, which ended the SVG early in the browser (a
    blank figure, which ``mkdocs build --strict`` does not notice). Inside a <div> it is raw HTML to
    the closing tag, provided no line of it is blank; lines are trimmed, the metadata (a date) left
    out."""
    import io
    import re

    import matplotlib.pyplot as plt

    fig.tight_layout()
    buf = io.StringIO()
    fig.savefig(buf, format="svg", metadata={"Date": None})
    plt.close(fig)
    svg = buf.getvalue()
    svg = re.sub(r"\s*<metadata>.*?</metadata>", "", svg[svg.index("<svg") :], flags=re.S)
    lines = [ln.strip() for ln in svg.splitlines() if ln.strip()]
    return '<div class="rsjax-figure">\n' + "\n".join(lines) + "\n</div>"


def _fill(markdown: str, report: dict) -> str:
    import re

    rows = {r["name"]: r for r in report["results"]}

    def field(m):
        kind, rest = m.group(1), m.group(2).split()
        if kind == "bench":
            name, key, fmt = (rest + [""])[:3]
            return format(rows[name][key], fmt)
        if kind == "case":
            key, fmt = (rest + [""])[:2]
            return format(report["case"][key], fmt)
        return str(report["machine"][rest[0]])

    return re.sub(r"\{\{(bench|case|machine) ([^}]+)\}\}", field, markdown)


# ---- the architecture page's drawing of the layers ----------------------------------------

ARCH_MARKER = "<!-- rsjax-architecture-figure -->"
# top to bottom: (layer, what is in it); each layer calls only the layers below it
LAYERS = [
    ("rsjax.cli", "parser -> one command per subcommand -> the result's summary(); --out / --plots"),
    ("apps", "_explore/: rsjax.explore, ipywidgets over settle, the slowest trajectory and floquet"),
    ("API", "simulate  settle  settle_surface  floquet  landscape  run_sweep  gradient  tune  bench"),
    ("inputs", "_checks.py: every check, before anything compiles (ValueError naming the input)"),
    (
        "results",
        "Solution  Settle  SettleSurface  Floquet  Gradient  Tuning  Landscape\n"
        "_summary (summary, repr)   _cf (CF datasets)   _plot/ (figures)",
    ),
    (
        "_engine/",
        "the one batched layer: vmap, blocks, early exit, shard_map over the cores\n"
        "_config _layout _schedule _compile _kernels _fusion _fast _careful _locate\n"
        "tol: _pairs _adaptive_lane _adaptive _tol (per-lane adaptive steps, certified)",
    ),
    ("kernels", "_model _laws _reference _steppers _events _rosenbrock  (ONE trajectory each)"),
]


def architecture_figure() -> str:
    """The layers as boxes, top (the CLI) to bottom (the one-trajectory kernels), inline SVG."""

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import FancyBboxPatch

    n = len(LAYERS)
    fig, ax = plt.subplots(figsize=(8, 0.95 * n))
    ax.set_xlim(0, 10)
    ax.set_ylim(0, n)
    ax.axis("off")
    for i, (name, what) in enumerate(LAYERS):
        y = n - 1 - i
        ax.add_patch(
            FancyBboxPatch(
                (0.1, y + 0.12),
                9.8,
                0.7,
                boxstyle="round,pad=0.02",
                fc=plt.cm.Blues(0.08 + 0.07 * i),
                ec="0.3",
            )
        )
        ax.text(0.3, y + 0.47, name, fontsize=10, weight="bold", va="center")
        ax.text(2.0, y + 0.47, what, fontsize=7.5, va="center", family="monospace")
        if i < n - 1:
            ax.annotate(
                "",
                xy=(5.0, y - 0.17),
                xytext=(5.0, y + 0.11),
                arrowprops={"arrowstyle": "-|>", "lw": 1.2, "color": "0.2"},
            )
    return _svg(fig)


# ---- the notebook studies ----------------------------------------------------------------------


def _notebooks():
    import importlib.util

    spec = importlib.util.spec_from_file_location("_rsjax_docs_notebooks", _ROOT / "docs" / "notebooks.py")
    assert spec is not None and spec.loader is not None  # a .py file path always gets a source loader
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def on_files(files, config):
    """Add one generated page per notebook study, executed (or read from the cache) and rendered."""
    from mkdocs.structure.files import File

    nbs = _notebooks()
    quick = nbs.quick_mode()
    for path in nbs.NOTEBOOKS:
        if nbs.mode() == "skip":
            content = nbs.skipped_markdown(path)
        else:
            nb, _ = nbs.executed(path, quick)
            content = nbs.to_markdown(nb, f"notebooks/{path.name}", quick)
        files.append(File.generated(config, nbs.page_name(path), content=content))
    return files


def on_page_markdown(markdown: str, page, config, files) -> str:
    if MARKER in markdown:
        markdown = markdown.replace(MARKER, cli_markdown())
    if ARCH_MARKER in markdown:
        markdown = markdown.replace(ARCH_MARKER, architecture_figure())
    if TABLE_MARKER in markdown or FIGURE_MARKER in markdown or "{{bench " in markdown:
        report = _bench()
        markdown = markdown.replace(TABLE_MARKER, bench_table(report))
        markdown = markdown.replace(FIGURE_MARKER, bench_figure(report))
        markdown = _fill(markdown, report)
    return markdown
