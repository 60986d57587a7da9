# pyright: basic
"""User docs and the public API's docstrings speak to the user: no word of the project's issues
or their bars (targets), no private module path (``rsjax._engine._adaptive``) outside the one
page about the internals (docs/architecture.md), and no command that needs a file outside the
clone (``../shared/...``). The pages read: README.md, docs/*.md (the API pages included), and the
studies in notebooks/ (their prose is on the site)."""

from __future__ import annotations

import inspect
import pathlib
import re

import pytest

import rsjax

ROOT = pathlib.Path(__file__).resolve().parent.parent
PAGES = [
    ROOT / "README.md",
    *sorted((ROOT / "docs").rglob("*.md")),
    *sorted((ROOT / "notebooks").glob("*.py")),
]

TRACKER = re.compile(r"\bissues?\s*#?\d+|\bissue's\b|\bthe issue\b|\bthe bar\b|\bbar of\b", re.I)
PRIVATE = re.compile(r"\brsjax\._[A-Za-z]\w*")
# a relative path that climbs out of its page's folder ("../..."), or a path on the machine it was
# written on (/work/...); a climbing path passes where it names a file of the clone (a link
# between the docs' pages)
OUTSIDE = re.compile(r"(?<![\w.])(?:\.\./)+[\w./-]*[\w/]|/work/[\w./-]+")
# the page about the package's layers and modules names them by design
INTERNALS = {"docs/architecture.md"}
# known, in sentences that others own, each to go once fixed where it is written (non-strict: the
# check passes once they are): the bench's C baseline is moving into the clone
ELSEWHERE = {("docs/performance.md", "OUTSIDE"): "the bench's C baseline is to be the project's own"}


def _name(page: pathlib.Path) -> str:
    return page.relative_to(ROOT).as_posix()


def _hits(pattern, text: str, base: pathlib.Path = ROOT) -> list:
    """The matches of ``pattern`` in ``text`` with their context; for OUTSIDE only the paths that
    do not name a file or folder of the clone from ``base``."""
    out = []
    for m in pattern.finditer(text):
        if pattern is OUTSIDE and m.group(0).startswith(".."):
            target = (base / m.group(0)).resolve()
            if target.is_relative_to(ROOT) and target.exists():
                continue
        out.append(text[max(0, m.start() - 50) : m.end() + 30].replace("\n", " "))
    return out


def _page_cases():
    for page in PAGES:
        for what, pattern in (("TRACKER", TRACKER), ("PRIVATE", PRIVATE), ("OUTSIDE", OUTSIDE)):
            if what == "PRIVATE" and _name(page) in INTERNALS:
                continue
            reason = ELSEWHERE.get((_name(page), what))
            marks = [pytest.mark.xfail(reason=reason, strict=False)] if reason else []
            yield pytest.param(page, what, pattern, marks=marks, id=f"{_name(page)}-{what}")


@pytest.mark.parametrize("page, what, pattern", list(_page_cases()))
def test_the_pages_speak_to_the_user(page, what, pattern):
    hits = _hits(pattern, page.read_text(), page.parent)
    assert not hits, f"{_name(page)}: {what}:\n" + "\n".join(hits)


def _docstrings():
    """(where, docstring) of every public name and of the public methods and properties of the
    public classes."""
    for name in rsjax.__all__:
        obj = getattr(rsjax, name)
        if isinstance(obj, (str, int, float, tuple, dict, list)):
            continue
        yield name, inspect.getdoc(obj) or ""
        if inspect.isclass(obj):
            for attr, v in vars(obj).items():
                if attr.startswith("_"):
                    continue
                v = v.fget if isinstance(v, property) else getattr(v, "__func__", v)
                if callable(v) and v.__doc__:
                    yield f"{name}.{attr}", inspect.cleandoc(v.__doc__)


# public docstrings in modules others own (rsjax._simulate, rsjax._solution, rsjax._floquet), each
# to be reworded there; non-strict, so the check passes once they are
OWNED_ELSEWHERE = {"simulate", "Solution", "Solution.to_xarray", "Floquet.to_xarray"}


def _docstring_cases():
    for where, doc in _docstrings():
        marks = []
        if where in OWNED_ELSEWHERE:
            marks = [pytest.mark.xfail(reason="reworded where it is written", strict=False)]
        yield pytest.param(where, doc, marks=marks, id=where)


@pytest.mark.parametrize("where, doc", list(_docstring_cases()))
def test_public_docstrings_speak_to_the_user(where, doc):
    hits = _hits(TRACKER, doc) + _hits(PRIVATE, doc) + _hits(OUTSIDE, doc)
    assert not hits, f"{where}:\n" + "\n".join(hits)


def test_the_patterns_find_what_they_are_for():
    """The checks above can fail: each pattern finds the words it is for, and passes prose."""
    assert _hits(TRACKER, "as issue 13 reports") and _hits(TRACKER, "The issue's bar, reproduced")
    assert _hits(PRIVATE, "see rsjax._engine._adaptive") and not _hits(PRIVATE, "rsjax.simulate")
    assert _hits(OUTSIDE, "--yardstick ../shared/yardstick/rk4.c") and _hits(OUTSIDE, "/work/main/x")
    assert not _hits(OUTSIDE, "[Errata](../errata.md)", ROOT / "docs" / "api")
    assert not _hits(TRACKER, "a tqdm bar over the chunks; its bar stops at the estimate")
    assert len(list(_docstrings())) > 80  # the public names and their methods are all read
