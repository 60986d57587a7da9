"""Execute every study in notebooks/*.py (jupytext percent format) top to bottom with nbclient.

Each notebook is one test. By default the notebooks run in their QUICK mode
(RSJAX_NOTEBOOK_QUICK=1: small samples, grids and horizons); the full-size runs are marked slow
(--runslow). The kernel is this interpreter (a kernelspec written into a temporary JUPYTER_PATH),
matplotlib draws with Agg, and the kernels inherit the test run's compilation cache (RSJAX_CACHE_DIR,
set by conftest), shared with the rest of the suite (most of a quick run is XLA compilation).

Convention for a study: its answer is the last code cell, tagged "answer" (`# %% tags=["answer"]`),
and it must produce output (the one-paragraph answer built from computed values).
"""

from __future__ import annotations

import json
import os
import pathlib
import sys
import time

import pytest

NOTEBOOKS = sorted((pathlib.Path(__file__).resolve().parent.parent / "notebooks").glob("*.py"))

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
    assert json.loads(spec.read_text())["argv"][0] == sys.executable   # the venv's interpreter
    return {
        "JUPYTER_PATH": str(root / "share" / "jupyter"),
        "MPLBACKEND": "Agg",
        "PYDEVD_DISABLE_FILE_VALIDATION": "1",
    }


def _execute(path: pathlib.Path, env: dict, quick: bool, workdir: pathlib.Path, timeout: int):
    nb = jupytext.read(path)
    nb.metadata["kernelspec"] = {"name": KERNEL, "display_name": "rsjax test", "language": "python"}
    saved = {k: os.environ.get(k) for k in (*env, "RSJAX_NOTEBOOK_QUICK")}
    os.environ.update(env)
    os.environ["RSJAX_NOTEBOOK_QUICK"] = "1" if quick else "0"
    try:
        client = nbclient.NotebookClient(nb, kernel_name=KERNEL, timeout=timeout,
                                         resources={"metadata": {"path": str(workdir)}})
        t0 = time.perf_counter()
        client.execute()
        elapsed = time.perf_counter() - t0
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return nb, elapsed


def _check(nb, path):
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code, f"{path.name}: no code cells"
    for i, cell in enumerate(code):
        errors = [o for o in cell.get("outputs", []) if o.get("output_type") == "error"]
        assert not errors, f"{path.name}: code cell {i} raised {errors[0].get('ename')}"
    assert nb.cells[0].cell_type == "markdown" and "question" in nb.cells[0].source.lower(), \
        f"{path.name}: must open with a markdown cell stating the question"
    answers = [c for c in code if "answer" in c.metadata.get("tags", [])]
    assert len(answers) == 1, f"{path.name}: needs exactly one code cell tagged 'answer'"
    assert answers[0] is code[-1], f"{path.name}: the answer must be the last code cell"
    outputs = answers[0].get("outputs", [])
    shown = "".join(
        o.get("text", "") if o.get("output_type") == "stream"
        else "".join(o.get("data", {}).get("text/markdown", o.get("data", {}).get("text/plain", "")))
        for o in outputs)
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
