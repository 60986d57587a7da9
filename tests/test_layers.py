"""The imports inside rsjax run one way: no circle, and no module imports from a layer above its
own. Read from the source (ast), lazy imports inside functions included: a lazy import is still a
dependency, only a later one.

The layers, lowest first: the kernels (single-trajectory equations, parameters, checks, margins,
the reference solvers, process set-up) < the batched engine < the figures (they draw what they
are given, so the results' plot methods can call down into them, as python-control's timeresp
imports timeplot) < simulate and its results < the analyses built on simulate (settle, Floquet,
metrics, gradients, tuning, sweeps) < the applications over them (the explorer) < the package's
public API (rsjax/__init__) < the benchmark harness (it measures the public API as a user calls
it) < the command line < ``python -m rsjax``.
"""

from __future__ import annotations

import ast
import pathlib

ROOT = pathlib.Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "rsjax"

LAYERS = [
    (
        "kernels",
        [
            "_version",
            "_types",
            "_status",
            "_margins",
            "_params",
            "_checks",
            "_model",
            "_reference",
            "_laws",
            "_steppers",
            "_events",
            "_rosenbrock",
            "_coordinates",
            "_runtime",
            "_cf",
            "_ics",
            "_stats",
            "_options",
            "_rollout",
            "_oracles",
            "_interrupt",
            "_precision",
        ],
    ),
    ("engine", ["_engine"]),
    ("figures", ["_plot"]),
    ("results", ["_summary", "_simulate", "_solution", "_solution_arrays"]),
    (
        "analyses",
        ["_floquet", "_metrics", "_gradient", "_tune", "_settle", "_surface", "_sweep", "_landscape"],
    ),
    # applications over the analyses (the interactive explorer)
    ("apps", ["_explore"]),
    ("api", [""]),  # rsjax/__init__.py
    ("bench", ["_bench"]),
    ("cli", ["cli"]),
    ("main", ["__main__"]),
]


def _modules() -> dict[str, pathlib.Path]:
    """Every module of the package by dotted name (a package by its own name, for __init__)."""
    out = {}
    for path in PACKAGE.rglob("*.py"):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = path
    return out


MODULES = _modules()


def _layer(module: str) -> int:
    top = module.split(".")[1] if "." in module else ""
    for rank, (_, tops) in enumerate(LAYERS):
        if top in tops:
            return rank
    raise AssertionError(f"{module}: in no layer of tests/test_layers.py (add it where it belongs)")


def _resolve(module: str, node: ast.ImportFrom) -> str:
    if not node.level:
        return node.module or ""
    package = module if MODULES[module].name == "__init__.py" else module.rsplit(".", 1)[0]
    base = package.split(".")
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def imports(module: str) -> set[str]:
    """The rsjax modules ``module`` imports (at the top or inside a function), each as the
    module itself: ``from .x import y`` is rsjax.x.y where that is a module, else rsjax.x. A
    subpackage's __init__ counts as imported with its submodules (Python runs it first), except
    by the modules inside it."""
    tree = ast.parse(MODULES[module].read_text(), str(MODULES[module]))
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = _resolve(module, node)
            for a in node.names:
                found.add(f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base)
    out = set()
    for name in found:
        if name != "rsjax" and not name.startswith("rsjax."):
            continue
        parts = name.split(".")
        for i in range(2, len(parts) + 1):  # its parent packages, rsjax itself aside
            parent = ".".join(parts[:i])
            if parent in MODULES and not module.startswith(parent + ".") and parent != module:
                out.add(parent)
        if name == "rsjax" and module != "rsjax":
            out.add(name)
    return out


GRAPH = {m: imports(m) for m in MODULES}


def test_every_module_is_in_a_layer():
    for m in MODULES:
        _layer(m)


def test_no_import_runs_up_a_layer():
    up = [
        f"{m} ({LAYERS[_layer(m)][0]}) imports {t} ({LAYERS[_layer(t)][0]})"
        for m, targets in sorted(GRAPH.items())
        for t in sorted(targets)
        if _layer(t) > _layer(m)
    ]
    assert not up, "imports that run back up:\n" + "\n".join(up)


def test_no_circle():
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []
    circles = []

    def visit(m):
        state[m] = 1
        path.append(m)
        for t in sorted(GRAPH[m]):
            if state.get(t) == 1:
                circles.append(" -> ".join(path[path.index(t) :] + [t]))
            elif t not in state:
                visit(t)
        path.pop()
        state[m] = 2

    for m in sorted(GRAPH):
        if m not in state:
            visit(m)
    assert not circles, "import circles:\n" + "\n".join(circles)


def test_the_checker_sees_lazy_relative_and_absolute_imports():
    # the circle issue 22 found, and the arrows it named, are the kind of edge read here
    assert "rsjax._plot._solution" in GRAPH["rsjax._solution"]  # lazy, relative
    assert "rsjax._engine" in GRAPH["rsjax._bench._own"]  # lazy, absolute
    assert "rsjax._oracles" in GRAPH["rsjax._settle"]
    assert "rsjax._plot" in GRAPH["rsjax._sweep._figures"]  # a package's __init__ runs first
    assert "rsjax" in GRAPH["rsjax._bench._peers"]  # import rsjax


# ---- the test tree mirrors the package ---------------------------------------------------------------

TESTS = ROOT / "tests"
# a folder of tests/ per package of rsjax; helpers (the shared package) and data hold no tests
FOLDERS = {
    "engine": "_engine",
    "sweep": "_sweep",
    "explore": "_explore",
    "plot": "_plot",
    "cli": "cli",
    "bench": "_bench",
}
NOT_TESTS = {"helpers", "data", "__pycache__"}
# top-level modules that check the project rather than one module: docs/, notebooks/, the layers
# here, tests/data, and dt-or-tol at every public entry that takes both (issue 31)
PROJECT = {"test_docs", "test_notebooks", "test_layers", "test_oracle_data", "test_step_choice"}


def _test_modules() -> list[pathlib.Path]:
    return sorted(p for p in TESTS.rglob("test_*.py") if not NOT_TESTS & set(p.relative_to(TESTS).parts))


def test_the_test_tree_mirrors_the_package():
    folders = {p.name for p in TESTS.iterdir() if p.is_dir() and p.name not in NOT_TESTS}
    assert folders <= set(FOLDERS), f"tests/ folders that mirror no package: {folders - set(FOLDERS)}"
    assert all((PACKAGE / pkg / "__init__.py").exists() for pkg in FOLDERS.values())
    modules = _test_modules()
    top = [p.stem for p in modules if p.parent == TESTS]
    stray = [m for m in top if m not in PROJECT and not (PACKAGE / f"_{m[len('test_') :]}.py").exists()]
    assert not stray, f"top-level test modules named after no rsjax/_NAME.py: {stray}"
    names = [p.stem for p in modules]
    twice = sorted({n for n in names if names.count(n) > 1})
    assert not twice, f"test modules with the same file name (pytest imports them by it): {twice}"


def test_no_test_module_imports_another():
    modules = _test_modules()
    names = {p.stem for p in modules}
    bad = []
    for path in modules:
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            found = []
            if isinstance(node, ast.Import):
                found = [a.name.split(".")[0] for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
                found = [node.module.split(".")[0]]
            bad += [f"{path.relative_to(TESTS)} imports {n}" for n in found if n in names]
    assert len(names) > 30 and not bad, "share it through tests/helpers/ instead:\n" + "\n".join(bad)
