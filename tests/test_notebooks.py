"""Execute every study in notebooks/*.py (jupytext percent format) top to bottom with nbclient.

Each notebook is one test. By default the notebooks run in their QUICK mode
(RSJAX_NOTEBOOK_QUICK=1: small samples, grids and horizons); the full-size runs are marked slow
(--runslow). The kernel is this interpreter (a kernelspec written into a temporary JUPYTER_PATH),
matplotlib draws with the inline backend (each figure kept as a PNG output), and the kernels
inherit the test run's compilation cache (RSJAX_CACHE_DIR, set by conftest), shared with the rest
of the suite (most of a quick run is XLA compilation).

The quick executions go through docs/notebooks.py's cache in this run's folder, and the docs site
is built here too (``mkdocs build --strict``) from those same executed notebooks: each study runs
once per test run, and the built pages are checked to hold its outputs and figures.

Convention for a study: its answer is the last code cell, tagged "answer" (`# %% tags=["answer"]`),
and it must produce output (the one-paragraph answer built from computed values).
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import pytest
from helpers import load_module

ROOT = pathlib.Path(__file__).resolve().parent.parent
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.py"))

jupytext = pytest.importorskip("jupytext")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

KERNEL = "rsjax-test-python3"


@pytest.fixture(scope="session")
def kernel_env(tmp_path_factory):
    """A kernelspec that runs this interpreter, and the environment the kernels inherit."""
    from ipykernel.kernelspec import install

    root = tmp_path_factory.mktemp("jupyter")
    install(kernel_name=KERNEL, prefix=str(root))
    spec = root / "share" / "jupyter" / "kernels" / KERNEL / "kernel.json"
    assert spec.exists(), spec
    assert json.loads(spec.read_text())["argv"][0] == sys.executable  # the venv's interpreter
    return {
        "JUPYTER_PATH": str(root / "share" / "jupyter"),
        "MPLBACKEND": "Agg",
        "PYDEVD_DISABLE_FILE_VALIDATION": "1",
    }


def _docs_notebooks():
    """docs/notebooks.py: the one place a study is executed, cached for the docs site."""

    return load_module("_rsjax_docs_notebooks", ROOT / "docs" / "notebooks.py")


@pytest.fixture(scope="session", autouse=True)
def shared_cache():
    """The executed notebooks go to this run's folder (conftest's RSJAX_TEST_CACHE_DIR, shared by
    the xdist workers), where the docs build below finds them: each study is executed once per run,
    whichever of its test and the build comes first (the other waits on its lock, then reads it)."""
    os.environ["RSJAX_NOTEBOOK_CACHE"] = os.path.join(os.environ["RSJAX_TEST_CACHE_DIR"], "notebooks")
    os.environ["RSJAX_DOCS_NOTEBOOKS"] = "quick"
    return os.environ["RSJAX_NOTEBOOK_CACHE"]


def _execute(path: pathlib.Path, env: dict, quick: bool, workdir: pathlib.Path, timeout: int):
    nbs = _docs_notebooks()
    if quick:  # through the shared cache: the docs build renders this very execution
        return nbs.executed(path, quick=True, kernel=KERNEL, workdir=workdir, timeout=timeout, env=env)
    return nbs.execute(path, quick=False, kernel=KERNEL, workdir=workdir, timeout=timeout, env=env)


def _check(nb, path):
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code, f"{path.name}: no code cells"
    for i, cell in enumerate(code):
        errors = [o for o in cell.get("outputs", []) if o.get("output_type") == "error"]
        assert not errors, f"{path.name}: code cell {i} raised {errors[0].get('ename')}"
    assert nb.cells[0].cell_type == "markdown" and "question" in nb.cells[0].source.lower(), (
        f"{path.name}: must open with a markdown cell stating the question"
    )
    answers = [c for c in code if "answer" in c.metadata.get("tags", [])]
    assert len(answers) == 1, f"{path.name}: needs exactly one code cell tagged 'answer'"
    assert answers[0] is code[-1], f"{path.name}: the answer must be the last code cell"
    outputs = answers[0].get("outputs", [])
    shown = "".join(
        o.get("text", "")
        if o.get("output_type") == "stream"
        else "".join(o.get("data", {}).get("text/markdown", o.get("data", {}).get("text/plain", "")))
        for o in outputs
    )
    assert len(shown.strip()) > 100, f"{path.name}: the answer cell printed no answer"


def test_notebooks_found():
    assert NOTEBOOKS, "notebooks/*.py: no studies found"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_quick(path, kernel_env, tmp_path):
    nb, elapsed = _execute(path, kernel_env, quick=True, workdir=tmp_path, timeout=300)
    print(f"{path.name}: {elapsed:.1f} s (quick)")
    _check(nb, path)


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_full(path, kernel_env, tmp_path):
    nb, elapsed = _execute(path, kernel_env, quick=False, workdir=tmp_path, timeout=1800)
    print(f"{path.name}: {elapsed:.1f} s (full)")
    _check(nb, path)


# the docs page each study illustrates, which links to it
ILLUSTRATES = {
    "01_paper": "concepts",
    "02_convergence_time": "settling-time",
    "03_landscape": "landscapes",
    "04_gradients": "gradients",
    "05_explore": "explore",
}


def _article(html_file):
    html = html_file.read_text()
    return html[html.index("<article") : html.index("</article>")]


def test_mkdocs_build_strict_with_the_studies_rendered(tmp_path, kernel_env):
    """The whole site, strict (a broken reference or link fails), with every study on it: its
    answer's text and its figures (inline PNGs) in the built HTML, and the performance page made
    from benchmarks/standard.json."""
    pytest.importorskip("mkdocs")
    pytest.importorskip("mkdocstrings_handlers.python")
    pytest.importorskip("material")
    nbs = _docs_notebooks()
    executed = {p: _execute(p, kernel_env, True, tmp_path, 300)[0] for p in NOTEBOOKS}  # cached
    res = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env={**os.environ, "NO_MKDOCS_2_WARNING": "1"},
    )
    assert res.returncode == 0, res.stdout + res.stderr
    site = tmp_path / "site"
    assert (site / "api" / "engine" / "index.html").is_file()
    assert "usage: rsjax simulate" in (site / "cli" / "index.html").read_text()
    for path, nb in executed.items():
        page = (site / "notebooks" / path.stem / "index.html").read_text()
        assert "data:image/png;base64," in page, f"{path.name}: no figure on its page"
        answer = [c for c in nb.cells if "answer" in c.metadata.get("tags", [])][0]
        text = "".join(
            o.get("text", "") or "".join(o.get("data", {}).get("text/markdown", ""))
            for o in answer.get("outputs", [])
        )
        words = [w for w in text.split() if w.isalpha() and len(w) > 6][:5]
        assert words and all(w in page for w in words), (path.name, words)
        # linked from the studies' overview and from the page it illustrates (in the text, not the nav)
        assert f'href="{path.stem}/"' in _article(site / "notebooks" / "index.html"), path.name
        page = ILLUSTRATES[path.stem]
        assert f'href="../notebooks/{path.stem}/"' in _article(site / page / "index.html"), (path.name, page)
    # study 5's page shows the browser check's screenshot (a docs-image comment in the notebook)
    assert 'src="../../images/explore.png"' in (site / "notebooks" / "05_explore" / "index.html").read_text()
    perf = (site / "performance" / "index.html").read_text()
    report = json.loads((ROOT / "benchmarks" / "standard.json").read_text())
    fast = next(r for r in report["results"] if r["name"] == "rsjax-float64")
    assert f"{fast['traj_steps_per_s']:.3g}" in perf and "<svg" in perf and "{{bench" not in perf
    assert nbs.quick_mode()
