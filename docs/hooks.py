"""mkdocs hook: the CLI page is generated at build time from ``rsjax.cli.build_parser()``.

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
    for action in parser._actions:   # argparse keeps subparsers as one action; no public accessor
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _formatted(parser: argparse.ArgumentParser) -> str:
    old = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = str(WIDTH)   # argparse's HelpFormatter reads the width from here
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


def on_page_markdown(markdown: str, page, config, files) -> str:
    if MARKER in markdown:
        markdown = markdown.replace(MARKER, cli_markdown())
    return markdown
