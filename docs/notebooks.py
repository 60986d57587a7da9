"""The notebook studies (notebooks/*.py, jupytext percent format), executed once and shared by the
test suite and the docs site.

``executed(path)`` returns the executed notebook (nbformat), from a cache when one is there: the
cache key is the notebook's text, the mode (quick or full) and every rsjax source file, so an entry
can never be stale. The first caller executes it (nbclient, a fresh kernel) under a file lock and
writes the entry; a concurrent caller waits on the lock and reads it. tests/test_notebooks.py
executes through here and the docs build (docs/hooks.py) reads the same entries, so a test run
executes each notebook once, not once for the test and once for the site.

``to_markdown(nb)`` renders it for mkdocs: the markdown cells as they are, each code cell as a
Python block, its output below it (text as a text block, figures as inline PNG images, HTML as it
is). No nbconvert is needed.

Where: ``$RSJAX_NOTEBOOK_CACHE`` (the test suite points it into its per-run folder), else
``build/notebooks/`` (ignored by git). Mode: ``$RSJAX_DOCS_NOTEBOOKS`` = ``full`` (default: the
studies' own sizes, so the site shows their real answers; executed once per change of the sources,
then cached), ``quick`` (small samples: the test suite's, whose answers are not the studies') or
``skip`` (no study executed, each page says so: the browser check's build of the other pages).
Executed here, a study sees ``RSJAX_NOTEBOOK_STATIC=1``: its page will run no kernel, so what
only a live page can show (Study 5's widgets) is replaced by what a static one can.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import pathlib
import re
import sys

ROOT = pathlib.Path(__file__).resolve().parent.parent
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.py"))
# the kernel's matplotlib backend: Jupyter's inline one, so that every figure a cell shows is kept
# in its outputs as a PNG (Agg would draw nothing there)
BACKEND = "module://matplotlib_inline.backend_inline"
FORMAT = "3"  # of a cache entry: bump when how a notebook is executed changes
MODES = ("full", "quick", "skip")


def mode() -> str:
    """$RSJAX_DOCS_NOTEBOOKS: full (default), quick or skip."""
    m = os.environ.get("RSJAX_DOCS_NOTEBOOKS", "full")
    if m not in MODES:
        raise ValueError(f"RSJAX_DOCS_NOTEBOOKS: must be one of {', '.join(MODES)}, got {m!r}")
    return m


def quick_mode() -> bool:
    return mode() == "quick"


def cache_dir() -> pathlib.Path:
    d = pathlib.Path(os.environ.get("RSJAX_NOTEBOOK_CACHE") or ROOT / "build" / "notebooks")
    d.mkdir(parents=True, exist_ok=True)
    return d


def _key(path: pathlib.Path, quick: bool) -> str:
    h = hashlib.sha256()
    h.update(path.read_bytes())
    h.update(b"quick" if quick else b"full")
    h.update(f"{FORMAT} {BACKEND}".encode())
    for src in sorted((ROOT / "rsjax").rglob("*.py")):
        h.update(str(src.relative_to(ROOT)).encode())
        h.update(src.read_bytes())
    return h.hexdigest()[:16]


@contextlib.contextmanager
def _locked(lock: pathlib.Path):
    import fcntl

    with open(lock, "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def execute(
    path: pathlib.Path,
    quick: bool,
    kernel: str | None = None,
    workdir=None,
    timeout: int = 1800,
    env: dict | None = None,
):
    """Run the notebook top to bottom in a fresh kernel; returns (notebook, seconds)."""
    import time

    import jupytext
    import nbclient

    nb = jupytext.read(path)
    if kernel is not None:
        nb.metadata["kernelspec"] = {"name": kernel, "display_name": kernel, "language": "python"}
    env = {
        "PYDEVD_DISABLE_FILE_VALIDATION": "1",
        **(env or {}),
        "MPLBACKEND": BACKEND,
        "RSJAX_NOTEBOOK_QUICK": "1" if quick else "0",
        "RSJAX_NOTEBOOK_STATIC": "1",
    }
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        workdir = workdir or cache_dir() / "work"
        os.makedirs(workdir, exist_ok=True)
        client = nbclient.NotebookClient(
            nb,
            kernel_name=nb.metadata.get("kernelspec", {}).get("name", "python3"),
            timeout=timeout,
            resources={"metadata": {"path": str(workdir)}},
        )
        t0 = time.perf_counter()
        _run(client, path)
        return nb, time.perf_counter() - t0
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _run(client, path: pathlib.Path) -> None:
    """client.execute() on a thread of its own, so that a Ctrl-C reaches this one and not
    nbclient's own SIGINT handler (which cleans the kernel up twice and ends in an AssertionError
    traceback): the kernel, in a session of its own, is killed, and the build stops with one line
    and exit status 130; nothing is cached for the study."""
    import threading

    box: dict = {}

    def target():
        try:
            client.execute()
        except BaseException as e:  # re-raised below, on the caller's thread
            box["error"] = e

    thread = threading.Thread(target=target, name=f"rsjax-docs-{path.stem}", daemon=True)
    thread.start()
    try:
        while thread.is_alive():
            thread.join(0.2)
    except KeyboardInterrupt:
        _kill_kernel(client)
        thread.join(10)
        print(f"docs: interrupted while executing {path.name}; nothing cached for it", file=sys.stderr)
        raise SystemExit(130) from None
    if "error" in box:
        raise box["error"]


def _kill_kernel(client) -> None:
    """Kill the notebook's kernel and the processes of its session (it has its own)."""
    import signal

    provisioner = getattr(getattr(client, "km", None), "provisioner", None)
    pid = getattr(provisioner, "pid", None)
    if pid is None:
        return
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(os.getpgid(pid), signal.SIGKILL)


def executed(path: pathlib.Path, quick: bool | None = None, **kwargs):
    """The executed notebook, from the cache or executed now (and cached); returns (notebook,
    seconds spent executing here: 0.0 when it came from the cache)."""
    import nbformat

    quick = quick_mode() if quick is None else quick
    d = cache_dir()
    entry = d / f"{path.stem}.{'quick' if quick else 'full'}.{_key(path, quick)}.ipynb"
    with _locked(d / f"{path.stem}.lock"):
        if entry.exists():
            return nbformat.read(entry, as_version=4), 0.0
        nb, seconds = execute(path, quick, **kwargs)
        tmp = entry.with_suffix(f".writing-{os.getpid()}")
        nbformat.write(nb, tmp)
        os.replace(tmp, entry)
        mode = ".quick." if quick else ".full."
        for old in d.glob(f"{path.stem}{mode}*.ipynb"):  # other sources' entries: never read again
            if old != entry:
                old.unlink(missing_ok=True)
        return nb, seconds


def _output(o) -> str:
    kind = o.get("output_type")
    if kind == "stream":
        return "```text\n" + o.get("text", "").rstrip("\n") + "\n```"
    if kind == "error":
        return "```text\n" + "\n".join(o.get("traceback", [])) + "\n```"
    data = o.get("data", {})
    if "image/png" in data:
        png = data["image/png"].replace("\n", "")
        return f'<img alt="figure" class="rsjax-notebook-figure" src="data:image/png;base64,{png}">'
    if "text/html" in data:  # one raw HTML block for Markdown: no blank line may end it early
        body = "\n".join(ln for ln in "".join(data["text/html"]).splitlines() if ln.strip())
        return '<div class="rsjax-notebook-html">\n' + body + "\n</div>"
    if "text/markdown" in data:
        return "".join(data["text/markdown"])
    if "text/plain" in data:
        return "```text\n" + "".join(data["text/plain"]).rstrip("\n") + "\n```"
    return ""


def to_markdown(nb, source: str, quick: bool) -> str:
    """A docs page of the executed notebook ``nb`` (``source``: its path in the repository)."""
    mode = (
        (
            "Executed at build time in **quick mode** (`RSJAX_NOTEBOOK_QUICK=1`: small samples, "
            "grids and horizons, so its numbers are not the study's; `RSJAX_DOCS_NOTEBOOKS=full "
            "mkdocs build` runs the full sizes)"
        )
        if quick
        else "Executed at build time at full size"
    )
    out = []
    for i, cell in enumerate(nb.cells):
        if cell.cell_type == "markdown":
            # a picture of the docs' own (a screenshot) goes on the page only: in the notebook it is
            # an HTML comment, since Voila refuses a page whose image lies outside its folder
            out.append(re.sub(r"<!-- docs-image: (\S+) \| (.+?) -->", r"![\2](../\1)", cell.source))
            if i == 0:
                out.append(
                    f'!!! note "Executed from `{source}`"\n    {mode}. Open the source in '
                    "Jupyter with jupytext to rerun or change it."
                )
        elif cell.cell_type == "code":
            if cell.source.strip():
                out.append("```python\n" + cell.source + "\n```")
            out += [s for s in map(_output, cell.get("outputs", [])) if s]
    return "\n\n".join(out) + "\n"


def skipped_markdown(path: pathlib.Path) -> str:
    """The page of a study this build did not execute (RSJAX_DOCS_NOTEBOOKS=skip)."""
    title = next((ln[4:] for ln in path.read_text().splitlines() if ln.startswith("# # ")), path.stem)
    return (
        f"# {title}\n\nNot executed in this build (`RSJAX_DOCS_NOTEBOOKS=skip`, which builds the other "
        f"pages quickly); `mkdocs build` executes `notebooks/{path.name}` at full size.\n"
    )


def page_name(path: pathlib.Path) -> str:
    return f"notebooks/{path.stem}.md"


if __name__ == "__main__":  # python docs/notebooks.py: execute (or find) every study, say how long
    for p in NOTEBOOKS:
        _, s = executed(p)
        print(f"{p.name}: {s:.1f} s", file=sys.stderr)
