"""Ctrl-C while the docs build executes a study: one line, exit status 130, no traceback, and no
kernel left running (docs/notebooks.py runs nbclient on a thread of its own and kills the kernel's
session; nbclient's own SIGINT handler cleaned the kernel up twice and ended in an AssertionError
traceback)."""

from __future__ import annotations

import os
import pathlib
import signal
import subprocess
import sys
import textwrap
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent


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
