"""A docs-only griffe extension: render rsjax's plain-text docstrings as readable Markdown.

rsjax's docstrings are prose written for ``help()``: fields and arguments are described as runs of
``name: meaning`` lines, each continued on indented lines, and they cite objects with Sphinx roles
(``:class:`Solution```). Rendered as Markdown, such a run collapses into one paragraph and the roles
show as literal text. This extension changes what the docs site receives, never the sources:

- a run of ``label: text`` lines at the docstring's own indentation, each with its indented
  continuation lines, becomes a bullet list, one item per label, where the run has two items or
  an item continued on indented lines (Google-style parsing would otherwise turn such a line with
  indented lines below into an admonition); prose lines around the run stay as written;
- ``:class:`X```, ``:func:`X``` and similar roles become the code span ```X```;
- a ``*`` opening a shape such as ``(*B, 5)`` is escaped, so it does not start an emphasis.

Google-style sections (``Args:``, ``Attributes:`` and the like, a header alone on its line with
indented items) are left as they are for mkdocstrings to parse, so docstrings can move to them one
at a time.
"""

from __future__ import annotations

import re
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import griffe

    _Extension = griffe.Extension
else:
    try:  # the text transform is plain Python (tests/test_docs.py checks it without griffe installed)
        import griffe

        _Extension = griffe.Extension
    except ImportError:  # pragma: no cover
        griffe = None
        _Extension = object

# "name: text", "name (shape): text" or "a, b, c (unit): text"; not a lone "Header:" line
_LABEL = re.compile(r"^(?P<label>[A-Za-z_][^:`]{0,100}?):[ \t]+(?P<text>\S.*)$")
_ROLE = re.compile(r":(?:py:)?(?:class|func|meth|attr|mod|obj|data|exc):`~?([^`]+)`")
# "(*B, 5)" is a shape, not the start of an emphasis
_STAR = re.compile(r"(?<=[(\[\s,])\*(?=\w)")
# Google-style section and admonition headers ("Note: text", capitalised) stay for mkdocstrings'
# parser; a lower-case field called "params" is a field
_GOOGLE = {
    "args",
    "arguments",
    "params",
    "parameters",
    "attributes",
    "returns",
    "return",
    "yields",
    "raises",
    "warns",
    "examples",
    "example",
    "note",
    "notes",
    "warning",
    "warnings",
    "see also",
    "references",
    "todo",
    "other parameters",
    "keyword args",
    "keyword arguments",
    "receives",
    "methods",
    "functions",
    "classes",
    "modules",
}


def _is_label(line: str) -> bool:
    m = _LABEL.match(line)
    if not m:
        return False
    label = m.group("label")
    # a label is a name or a list of names, not a sentence
    if label[0].isupper() and label.strip().lower() in _GOOGLE:
        return False
    return ". " not in label and not label.endswith(".")


def _escape_stars(text: str) -> str:
    # outside code spans only: inside one a backslash would show
    parts = re.split(r"(`+[^`]*`+)", text)
    return "".join(p if i % 2 else _STAR.sub(r"\\*", p) for i, p in enumerate(parts))


def _convert(paragraph: list[str]) -> list[str]:
    """One paragraph: runs of ``label: text`` lines (with their indented continuations) become
    bullet lists where the run has two items or more, or an item continued on indented lines;
    everything else stays as written."""
    blocks: list[tuple[str, list[str]]] = []  # ("item", [first, continuation...]) or ("prose", [line])
    for line in paragraph:
        if _is_label(line):
            blocks.append(("item", [line]))
        elif line[:1] in (" ", "\t") and blocks and blocks[-1][0] == "item":
            blocks[-1][1].append(line)
        else:
            blocks.append(("prose", [line]))
    out: list[str] = []
    i = 0
    while i < len(blocks):
        if blocks[i][0] == "prose":
            out.extend(_escape_stars(x) for x in blocks[i][1])
            i += 1
            continue
        j = i
        while j < len(blocks) and blocks[j][0] == "item":
            j += 1
        run = [lines for _, lines in blocks[i:j]]
        if len(run) >= 2 or any(len(lines) > 1 for lines in run):
            if out and out[-1] != "":
                out.append("")
            for lines in run:
                m = _LABEL.match(lines[0])
                assert m is not None  # an "item" block starts with a line _LABEL matched
                rest = " ".join([m.group("text"), *(x.strip() for x in lines[1:])])
                rest = _escape_stars(rest)
                out.append(f"- `{m.group('label').strip()}`: {rest}")
            if j < len(blocks):
                out.append("")
        else:
            out.extend(_escape_stars(x) for lines in run for x in lines)
        i = j
    return out


def plaintext_to_markdown(text: str) -> str:
    """The Markdown the site renders for one (already dedented) docstring."""
    text = _ROLE.sub(r"`\1`", text)
    out: list[str] = []
    paragraph: list[str] = []

    def flush():
        out.extend(_convert(paragraph))
        paragraph.clear()

    for line in text.splitlines():
        if line.strip():
            paragraph.append(line)
        else:
            flush()
            out.append("")
    flush()
    return "\n".join(out)


class PlainTextDocstrings(_Extension):
    """Apply plaintext_to_markdown to every rsjax docstring griffe loads."""

    def on_instance(self, *, obj: griffe.Object, **kwargs) -> None:
        if obj.docstring is not None and obj.path.startswith("rsjax"):
            obj.docstring.value = plaintext_to_markdown(obj.docstring.value)
