"""What several test files share: hypothesis strategies, seeded initial conditions, a compile
counter, the in-process CLI runner, the paper's reference numbers and the stored data's folder.
The package's modules hold the rest of what tests share, never a test module: the independent
solvers (oracles, dense_reference; their values in tests/data/), the Dask worker-kill hook
(kill_hook), the sweep fault tests' damage (faults), the near-miss contract on stored lanes (lanes)
and test_dips' search (dips)."""

from __future__ import annotations

import contextlib
import importlib.util
import io
import math
import pathlib
import types

import jax
import numpy as np
from hypothesis import settings
from hypothesis import strategies as st

import rsjax

DATA = pathlib.Path(__file__).resolve().parent.parent / "data"  # tests/data

# ---- the paper's point -------------------------------------------------------------------------------

PAPER_HITTING_TIME = 137.916  # eq. (18): the hitting time at (0, 0, 0, -1, 1)
PAPER_RHO = 0.954797  # the Floquet spectral radius there (independent stiff solver)
EPS = rsjax.PAPER_VALUES["eps"]
T_PAPER = rsjax.PAPER_VALUES["T"]
M_PAPER = rsjax.PAPER_VALUES["M"]

# ---- hypothesis ------------------------------------------------------------------------------------

SETTINGS = settings(max_examples=50, deadline=None)

scalar = st.floats(-10.0, 10.0, allow_nan=False, allow_infinity=False)
state5 = st.tuples(scalar, scalar, scalar, scalar, scalar)
gain = st.floats(0.1, 20.0)
amplitude = st.floats(0.1, 5.0)
period = st.floats(0.5, 30.0)
time = st.floats(0.0, 100.0)
# a direction in R^5 (not normalised), bounded away from 0
direction = st.tuples(*[st.floats(-1.0, 1.0)] * 5).filter(lambda d: math.fsum(a * a for a in d) > 1e-6)


# ---- initial conditions ------------------------------------------------------------------------------


def unit(rng, n, radius=1.0):
    """n points drawn uniformly on the sphere of the given radius, from a numpy Generator."""
    d = rng.normal(size=(n, 5))
    return radius * d / np.linalg.norm(d, axis=1, keepdims=True)


def sphere_ics(n, seed, radius=1.0):
    """unit() from a fresh Generator seeded with ``seed``."""
    return unit(np.random.default_rng(seed), n, radius)


def load_module(name: str, path) -> types.ModuleType:
    """The Python file at ``path`` (not on sys.path: docs/*.py, tests/data's generators) imported as
    module ``name``."""
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None, f"cannot import {path}"
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# ---- compilations ------------------------------------------------------------------------------------


class CompileCounter:
    """Counts XLA backend compilations (persistent-cache loads included) while active; ``names``
    lists the compiled functions, for the failure message."""

    EVENT = "/jax/core/compile/backend_compile_duration"

    def __enter__(self):
        self.names = []
        jax.monitoring.register_event_duration_secs_listener(self._cb)
        return self

    def _cb(self, event, duration_secs, **kwargs):
        if event == self.EVENT:
            self.names.append(kwargs.get("fun_name"))

    @property
    def n(self) -> int:
        return len(self.names)

    def __exit__(self, *exc):
        jax.monitoring.unregister_event_duration_listener(self._cb)
        return False


# ---- the command line, in this process ------------------------------------------------------------


class CliResult:
    """What a CompletedProcess offers the checks: returncode, stdout, stderr; and compiles, the XLA
    compilations the command caused."""

    def __init__(self, returncode, stdout, stderr, compiles):
        self.returncode, self.stdout, self.stderr, self.compiles = returncode, stdout, stderr, compiles


def run_cli_here(argv) -> CliResult:
    """rsjax.cli.main(argv) in this process, with stdout and stderr captured and argparse's
    SystemExit turned into the return code. It shares this process's compiled engines and the test
    run's compilation cache (conftest sets RSJAX_CACHE_DIR, which the CLI switches on)."""
    from rsjax import cli

    out, err = io.StringIO(), io.StringIO()
    with CompileCounter() as cc, contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = cli.main([str(a) for a in argv])
        except SystemExit as e:
            code = e.code
    return CliResult(code, out.getvalue(), err.getvalue(), list(cc.names))
