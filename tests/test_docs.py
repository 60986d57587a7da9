"""The docs site stays in step with the package.

Fast checks (no mkdocs needed): every name in ``rsjax.__all__`` has exactly one ``::: rsjax.NAME``
entry in the API reference pages under docs/api/, and nothing else has one; every public name has a
docstring (for constants: an attribute docstring, the string literal right after the assignment,
which is what mkdocstrings renders); the CLI page generator in docs/hooks.py covers every
subcommand; the docstring transform in docs/griffe_plaintext.py keeps prose and converts field
lists; the README is a tour (at most 200 lines, the Quick start's two commands unchanged, the
float64 and RSJAX_FUSION notes on its first screen, its links alive) and what it used to say is on
the docs pages; the performance page is filled from benchmarks/standard.json. The full ``mkdocs
build --strict`` runs in tests/test_notebooks.py, with the studies it renders.

The user docs and the public docstrings speak to the user (no tracker words, private module paths
or paths outside the clone), and Ctrl-C while the docs build executes a study ends in one line.
"""

from __future__ import annotations

import ast
import importlib
import importlib.util
import inspect
import os
import pathlib
import re
import signal
import subprocess
import sys
import textwrap
import time

import pytest
from helpers import load_module

import rsjax

ROOT = pathlib.Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
API_PAGES = sorted((DOCS / "api").glob("*.md"))

# Public names without a docstring yet. Add a docstring, then remove the name here (the test
# fails both on a new undocumented name and on a name listed here that has gained a docstring).
KNOWN_UNDOCUMENTED: set = set()


def _load(name: str):
    return load_module(f"_rsjax_docs_{name}", DOCS / f"{name}.py")


def _directives() -> dict[str, list[str]]:
    """``::: target`` lines of the API pages: target -> the pages naming it."""
    found: dict[str, list[str]] = {}
    for page in API_PAGES:
        for m in re.finditer(r"^:::\s*(\S+)\s*$", page.read_text(), re.M):
            found.setdefault(m.group(1), []).append(page.name)
    return found


def test_api_reference_covers_every_public_name_once():
    found = _directives()
    private = sorted(t for t in found if not re.fullmatch(r"rsjax\.[A-Za-z][A-Za-z0-9_]*", t))
    assert not private, f"API pages must name the public rsjax namespace, not private modules: {private}"
    documented = {t.split(".", 1)[1] for t in found}
    missing = sorted(set(rsjax.__all__) - documented)
    extra = sorted(documented - set(rsjax.__all__))
    twice = sorted(t for t, pages in found.items() if len(pages) > 1)
    assert not missing, f"public names with no API entry (add `::: rsjax.NAME` to a docs/api page): {missing}"
    assert not extra, f"API entries for names not in rsjax.__all__: {extra}"
    assert not twice, f"names documented more than once: {twice}"


def test_every_api_page_is_in_the_nav():
    config = (ROOT / "mkdocs.yml").read_text()
    assert API_PAGES
    for page in API_PAGES:
        assert f"api/{page.name}" in config, f"docs/api/{page.name} is not in mkdocs.yml's nav"


def _assigned(node) -> list[str]:
    """The names a module-level statement assigns (none for anything but an assignment)."""
    if isinstance(node, ast.Assign):
        return [t.id for t in node.targets if isinstance(t, ast.Name)]
    if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
        return [node.target.id]
    return []


def _defining_module(
    name: str, module: pathlib.Path, depth: int = 0
) -> tuple[ast.Module, pathlib.Path] | None:
    """Follow ``from .x import name`` from rsjax/__init__.py to the module that assigns ``name``."""
    tree = ast.parse(module.read_text())
    for node in tree.body:
        if name in _assigned(node):
            return tree, module
    if depth > 4:
        return None
    for node in tree.body:
        if (
            isinstance(node, ast.ImportFrom)
            and node.level >= 1
            and any((a.asname or a.name) == name for a in node.names)
        ):
            base = module.parent
            for _ in range(node.level - 1):
                base = base.parent
            parts = (node.module or "").split(".") if node.module else []
            target = base.joinpath(*parts)
            for candidate in (target.with_suffix(".py"), target / "__init__.py"):
                if candidate.is_file():
                    return _defining_module(name, candidate, depth + 1)
    return None


def _has_attribute_docstring(name: str) -> bool:
    found = _defining_module(name, ROOT / "rsjax" / "__init__.py")
    if found is None:
        return False
    tree, _ = found
    body = tree.body
    for i, node in enumerate(body[:-1]):
        if name in _assigned(node):
            nxt = body[i + 1]
            return (
                isinstance(nxt, ast.Expr)
                and isinstance(nxt.value, ast.Constant)
                and isinstance(nxt.value.value, str)
                and bool(nxt.value.value.strip())
            )
    return False


def _has_docstring(name: str) -> bool:
    obj = getattr(rsjax, name)
    if inspect.isclass(obj):
        doc = obj.__dict__.get("__doc__") or ""
        # dataclasses and NamedTuples write "Name(field, ...)" where the class has no docstring
        generated = doc.startswith(f"{obj.__name__}(") and "\n" not in doc.strip()
        return bool(doc.strip()) and not generated
    if inspect.isfunction(obj) or inspect.isbuiltin(obj):
        return bool((obj.__doc__ or "").strip())
    return _has_attribute_docstring(name)  # a constant: the string right after its assignment


def test_every_public_name_has_a_docstring():
    missing = {name for name in rsjax.__all__ if not _has_docstring(name)}
    new = sorted(missing - KNOWN_UNDOCUMENTED)
    fixed = sorted(KNOWN_UNDOCUMENTED - missing)
    assert not new, f"public names without a docstring: {new}"
    assert not fixed, f"these have a docstring now: remove them from KNOWN_UNDOCUMENTED: {fixed}"


# The modules the README and the docs name: ``rsjax._x`` (dotted, perhaps with an attribute after
# it), ``rsjax/_x.py`` and, in backticks, paths relative to rsjax/ (``_x.py``, ``_x/``, ``_x/_y.py``).
_DOTTED = re.compile(r"\brsjax((?:\._?[A-Za-z]\w*)+)")
_PATH = re.compile(r"\brsjax/((?:_?\w+/)*_?\w+\.py)\b")
_BARE = re.compile(r"`(_[a-z]\w*(?:/_?\w+)*(?:\.py|/))`")


def _module_mentions() -> list[tuple[str, str]]:
    out = []
    for page in [ROOT / "README.md", *sorted(DOCS.glob("*.md")), *API_PAGES]:
        text = page.read_text()
        name = page.relative_to(ROOT).as_posix()
        out += [(name, "rsjax" + m.group(1)) for m in _DOTTED.finditer(text)]
        out += [(name, "rsjax/" + m.group(1)) for m in _PATH.finditer(text)]
        out += [(name, "rsjax/" + m.group(1)) for m in _BARE.finditer(text)]
    return out


def _resolves(mention: str) -> bool:
    """A path names a file or folder of the package; a dotted name is a module, or a module and
    attributes of it (rsjax._margins.WINDOW)."""
    if "/" in mention:
        return (ROOT / mention).exists()
    parts = mention.split(".")
    for i in range(len(parts), 0, -1):
        try:
            if importlib.util.find_spec(".".join(parts[:i])) is None:
                continue
        except ModuleNotFoundError:  # a module's attribute asked for as a submodule
            continue
        obj = importlib.import_module(".".join(parts[:i]))
        try:
            for attr in parts[i:]:
                obj = getattr(obj, attr)
        except AttributeError:
            return False
        return True
    return False


# Mentions known to be stale, each to be fixed where it is written and then removed here (the test
# fails both on a new stale mention and on a listed one that has been fixed). The reference solvers
# moved from rsjax._bench._oracles to rsjax._oracles (issue 22) while the README was being
# rewritten on another branch.
KNOWN_STALE: set = set()


def test_every_module_the_docs_name_exists():
    mentions = _module_mentions()
    assert len(mentions) > 20  # the patterns still match how the docs write modules
    missing = {f"{page}: {m}" for page, m in mentions if not _resolves(m)}
    assert not missing - KNOWN_STALE, "names of modules that do not exist:\n" + "\n".join(
        sorted(missing - KNOWN_STALE)
    )
    assert not KNOWN_STALE - missing, (
        f"fixed, so to be removed from KNOWN_STALE: {sorted(KNOWN_STALE - missing)}"
    )


def test_cli_page_is_generated_for_every_subcommand(monkeypatch):
    hooks = _load("hooks")
    from rsjax.cli import build_parser

    page = hooks.on_page_markdown("intro\n\n" + hooks.MARKER + "\n", page=None, config=None, files=None)
    assert hooks.MARKER not in page
    names = list(hooks._subcommands(build_parser()))
    assert {"simulate", "settle", "sweep"} <= set(names)
    for name in names:
        assert f"## `rsjax {name}` {{#rsjax-{name}}}" in page
        assert f"usage: rsjax {name}" in page
    for columns in ("40", "300"):  # the same page whatever terminal builds the site
        monkeypatch.setenv("COLUMNS", columns)
        assert hooks.cli_markdown() in page


def test_docstring_transform():
    to_md = _load("griffe_plaintext").plaintext_to_markdown
    fields = (
        "Summary line.\n\n"
        "method: the integrator.\n"
        "final_state (*B, 5): where it stops,\n"
        "    continued here.\n"
        "The rest is prose."
    )
    assert to_md(fields) == (
        "Summary line.\n\n"
        "- `method`: the integrator.\n"
        "- `final_state (*B, 5)`: where it stops, continued here.\n\n"
        "The rest is prose."
    )
    prose = "The step: ``dt`` (default 0.01 s), or tol;\nboth on one line each."
    assert to_md(prose) == prose
    assert to_md("Build :class:`Params` from (*B, 5).") == "Build `Params` from (\\*B, 5)."
    google = "Summary.\n\nArgs:\n    x: the input.\n\nNote: a title\n    and its body."
    assert to_md(google) == google


# The full `mkdocs build --strict` runs in tests/test_notebooks.py, beside the studies it renders
# (one execution of each notebook serves both).


README = (ROOT / "README.md").read_text()


def test_readme_is_a_tour_with_the_quick_start_unchanged():
    lines = README.splitlines()
    assert len(lines) <= 200, f"README.md has {len(lines)} lines; it is a tour, the rest is on the site"
    quick = README.split("## Quick start", 1)[1].split("```", 2)[1]
    assert quick == "\nbash scripts/quickstart.sh paper\nbash scripts/quickstart.sh test\n", quick
    first_screen = "\n".join(lines[:40])
    assert "jax_enable_x64" in first_screen and "RSJAX_FUSION=off" in first_screen
    for target in re.findall(r"\]\(([^)#]+)\)", README):
        if not target.startswith("http"):
            assert (ROOT / target).exists(), f"README links to {target}, which does not exist"


def test_every_docs_page_is_in_the_nav():
    config = (ROOT / "mkdocs.yml").read_text()
    for page in DOCS.glob("*.md"):
        assert f" {page.name}" in config, f"docs/{page.name} is not in mkdocs.yml's nav"
    for nb in (ROOT / "notebooks").glob("*.py"):
        assert f"notebooks/{nb.stem}.md" in config, f"{nb.name} has no page in mkdocs.yml's nav"


def test_the_facts_the_readme_gave_are_on_the_site():
    """What moved from the README to the docs pages is still said there (spot checks, one per page)."""
    facts = {
        "concepts.md": [
            "entry_margin",
            "prior_margin",
            "near_miss",
            "tol_halvings",
            "ROS34PW2",
            "product=True",
            "Options(records=False)",
        ],
        "settling-time.md": [
            "T_estimate",
            "exceedance",
            "quantiles",
            "worst_verified",
            "survival_curve",
            "near_miss_flags",
            "Kaplan-Meier",
        ],
        "floquet.md": ["Magnus", "0.954797"],
        "landscapes.md": ["hitting_time_max", "chunk"],
        "sweep-config.md": [
            "SweepConfig.from_dict",
            "peak_control_bound",
            "near_miss_margin",
            "chunk_size",
            "log = true",
            "--set grid.k_u.num=4",
        ],
        "gradients.md": ["jax.checkpoint", "optax"],
        "reliability.md": ["STORE.lock", "SHA-256"],
        "performance.md": ["<!-- rsjax-bench-table -->", "RSJAX_FUSION=off", "{{bench rsjax-float64"],
        "architecture.md": ["_engine/", "_summary.py", "ONE trajectory"],
        "errata.md": ["zh5", "latches"],
        "getting-started.md": ["jax_enable_x64", "Dependencies"],
    }
    for page, needles in facts.items():
        text = (DOCS / page).read_text()
        missing = [n for n in needles if n not in text]
        assert not missing, f"docs/{page} lacks {missing}"
    assert "placeholder" not in (DOCS / "architecture.md").read_text()


def test_performance_page_is_filled_from_the_json():
    hooks = _load("hooks")
    page = hooks.on_page_markdown((DOCS / "performance.md").read_text(), page=None, config=None, files=None)
    assert "{{" not in page and hooks.TABLE_MARKER not in page and hooks.FIGURE_MARKER not in page
    import json

    report = json.loads((ROOT / "benchmarks" / "standard.json").read_text())
    for r in report["results"]:
        assert f"| {r['name']} | {r['n']} | {r['traj_steps_per_s']:.3g} |" in page, r["name"]
    assert "<svg" in page


def _rendered_svg(markdown_text: str) -> list[str]:
    """The tags inside the first <svg> of the page as Python-Markdown renders it with the site's
    extensions (mkdocs.yml), in order; an early </svg> ends the list where the browser would."""
    from html.parser import HTMLParser

    import markdown
    import yaml

    exts = [
        e if isinstance(e, str) else next(iter(e))
        for e in yaml.safe_load((ROOT / "mkdocs.yml").read_text())["markdown_extensions"]
    ]
    html = markdown.markdown(markdown_text, extensions=exts)

    class Tags(HTMLParser):
        def __init__(self):
            super().__init__()
            self.depth, self.tags, self.done = 0, [], False

        def handle_starttag(self, tag, attrs):
            if self.done:
                return
            if tag == "svg":
                self.depth += 1
            if self.depth:
                self.tags.append(tag)

        def handle_endtag(self, tag):
            if tag == "svg" and self.depth:
                self.depth -= 1
                self.done = not self.depth

    p = Tags()
    p.feed(html)
    return p.tags


def test_inline_figures_survive_markdown_whole():
    """The Performance and Architecture figures are inline SVG: Markdown once broke them with <p>
    and <br /> (the browser ended the SVG there: a blank figure). Each renders with every shape
    of the drawing and no paragraph or line break inside (tests/explore/test_explore_browser.py checks
    them on screen)."""
    hooks = _load("hooks")
    report = hooks._bench()
    for name, svg in (("architecture", hooks.architecture_figure()), ("bench", hooks.bench_figure(report))):
        tags = _rendered_svg(f"Some text.\n\n{svg}\n\nMore text.\n")
        assert "p" not in tags and "br" not in tags, name
        for shape in ("path", "g"):  # matplotlib writes text as paths too
            assert tags.count(shape) == len(re.findall(rf"<{shape}[\s>/]", svg)) > 0, (name, shape)


def test_docs_build_runs_the_studies_at_full_size_unless_told(monkeypatch):
    """The site shows the studies' real answers: the docs build executes them in full mode unless
    RSJAX_DOCS_NOTEBOOKS says quick (the suite's) or skip (each page then says it was not run)."""
    nbs = _load("notebooks")
    monkeypatch.delenv("RSJAX_DOCS_NOTEBOOKS", raising=False)
    assert nbs.mode() == "full" and not nbs.quick_mode()
    monkeypatch.setenv("RSJAX_DOCS_NOTEBOOKS", "quick")
    assert nbs.quick_mode()
    monkeypatch.setenv("RSJAX_DOCS_NOTEBOOKS", "fast")
    with pytest.raises(ValueError, match="^RSJAX_DOCS_NOTEBOOKS: must be one of full, quick, skip"):
        nbs.mode()
    page = nbs.skipped_markdown(ROOT / "notebooks" / "05_explore.py")
    assert page.startswith("# Study 5: exploring the gains by hand\n") and "Not executed" in page


def test_getting_started_lists_every_extra_and_no_empty_heading():
    import tomllib

    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    text = (DOCS / "getting-started.md").read_text()
    missing = [e for e in extras if f"| `{e}` |" not in text]
    assert not missing, f"getting-started.md's table of extras lacks {missing}"
    # a heading followed by one of its own level or above, with nothing between: an empty section
    heads = [(m.start(), m.end(), len(m[1]), m[0]) for m in re.finditer(r"^(#+) .+$", text, re.M)]
    empty = [h[3] for h, nxt in zip(heads, heads[1:]) if not text[h[1] : nxt[0]].strip() and nxt[2] <= h[2]]
    assert not empty, f"headings with nothing under them: {empty}"


def test_the_documented_voila_command_is_the_browser_checks():
    """docs/explore.md gives scripts/voila.sh, which is what tests/explore/test_explore_browser.py runs."""
    assert "bash scripts/voila.sh" in (DOCS / "explore.md").read_text()
    browser = (ROOT / "tests" / "explore" / "test_explore_browser.py").read_text()
    assert 'VOILA = ROOT / "scripts" / "voila.sh"' in browser and '["bash", str(VOILA)' in browser
    assert "extension_denylist" not in browser  # the script's, not the test's own


def test_concepts_gives_the_near_miss_rate_once():
    text = (DOCS / "concepts.md").read_text()
    assert "37 of 4096 (0.9%)" in text and "0.6%" not in text and "two in a thousand" not in text


# ---- the user docs speak to the user ----
# User docs and the public API's docstrings speak to the user: no word of the project's issues
# or their bars (targets), no private module path (``rsjax._engine._adaptive``) outside the one
# page about the internals (docs/architecture.md), and no command that needs a file outside the
# clone (``../shared/...``). The pages read: README.md, docs/*.md (the API pages included), and the
# studies in notebooks/ (their prose is on the site).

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
ELSEWHERE: dict[tuple[str, str], str] = {}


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


# public docstrings still to be reworded where they are written (none left)
OWNED_ELSEWHERE: set[str] = set()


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


# ---- the docs build interrupted ----
# Ctrl-C while the docs build executes a study: one line, exit status 130, no traceback, and no
# kernel left running (docs/notebooks.py runs nbclient on a thread of its own and kills the kernel's
# session; nbclient's own SIGINT handler cleaned the kernel up twice and ended in an AssertionError
# traceback).


def test_an_interrupted_study_ends_in_one_line(tmp_path):
    marker = tmp_path / "running"
    study = tmp_path / "slow.py"
    study.write_text(
        textwrap.dedent(
            f"""\
            # %%
            import os, pathlib, time
            pathlib.Path({str(marker)!r}).write_text(str(os.getpid()))
            time.sleep(120)
            """
        )
    )
    script = (
        "import importlib.util, pathlib, sys\n"
        f"spec = importlib.util.spec_from_file_location('nbs', {str(ROOT / 'docs' / 'notebooks.py')!r})\n"
        "nbs = importlib.util.module_from_spec(spec); spec.loader.exec_module(nbs)\n"
        f"nbs.execute(pathlib.Path({str(study)!r}), quick=True, workdir={str(tmp_path)!r})\n"
    )
    env = dict(os.environ, RSJAX_NOTEBOOK_CACHE=str(tmp_path / "cache"))
    proc = subprocess.Popen(
        [sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env
    )
    deadline = time.monotonic() + 120
    while not marker.exists():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "the study's kernel did not start"
        time.sleep(0.2)
    kernel = int(marker.read_text())
    proc.send_signal(
        signal.SIGINT
    )  # what a terminal's Ctrl-C sends the build (the kernel has its own session)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, (out, err)
    assert "Traceback" not in err and "AssertionError" not in err, err
    assert err.strip().splitlines()[-1] == "docs: interrupted while executing slow.py; nothing cached for it"
    time.sleep(0.5)
    try:
        os.kill(kernel, 0)
    except ProcessLookupError:
        pass
    else:
        raise AssertionError(f"the kernel {kernel} is still running")
