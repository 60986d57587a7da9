# pyright: basic
"""float64 inside rsjax's own calls, whatever the caller's JAX is set to; and (once the
process-wide switch goes) a user's float32 JAX code unchanged by ``import rsjax``."""

import subprocess
import sys

import jax
import numpy as np
import pytest

import rsjax


def test_rsjax_calls_run_in_float64_under_a_float32_caller():
    """A caller's own x64-off context does not reach into rsjax's calls: the paper's hitting time
    to the engine's float64 digits, handed back as numpy float64."""
    with jax.enable_x64(False):
        sol = rsjax.simulate(rsjax.PAPER_X0, tf=200.0)
        res = rsjax.settle(0.05, 0.3, count=4, tf=200.0, verify=False)
        rerun = sol.with_trajectory(0, points=100)
    assert isinstance(sol.hitting_time, np.ndarray) and sol.hitting_time.dtype == np.float64
    assert float(sol.hitting_time) == pytest.approx(137.916381, abs=5e-7)
    assert res.hitting_times.dtype == np.float64
    assert rerun.states is not None and rerun.states.dtype == np.float64
    # the mechanism itself: JAX's own default dtype inside a wrapped call, and back outside it
    from rsjax._precision import scoped

    with jax.enable_x64(False):
        inside = scoped(lambda: jax.numpy.ones(1).dtype)()
        outside = jax.numpy.ones(1).dtype
    assert (inside, outside) == (np.float64, np.float32)


def test_the_wrapped_entry_points_keep_their_names_and_docs():
    import inspect

    from rsjax import _precision, _settle, _simulate

    # wrapped in rsjax/__init__.py (a module others own), or where it is defined
    assert rsjax.simulate.__wrapped__ is _simulate.simulate and rsjax.settle is _settle.settle
    for public, inner in ((rsjax.simulate, _simulate.simulate), (rsjax.settle, _settle.settle.__wrapped__)):
        assert public.__doc__ == inner.__doc__
        assert inspect.signature(public) == inspect.signature(inner)
    assert _precision.scoped(len)("abc") == 3


@pytest.mark.xfail(
    strict=True,
    reason="import rsjax keeps the process-wide jax_enable_x64: the engine now runs without it, but "
    "the pure-JAX paths of the package and the tests still assume it (a notebook's plot fails)",
)
def test_a_users_float32_code_runs_unchanged_after_import():
    code = (
        "import jax, jax.numpy as jnp\n"
        "before = (jnp.ones(3) / 3).dtype, jax.jit(lambda x: x * 2)(jnp.arange(3.0)).dtype\n"
        "import rsjax\n"
        "after = (jnp.ones(3) / 3).dtype, jax.jit(lambda x: x * 2)(jnp.arange(3.0)).dtype\n"
        "print(before, after, jax.config.jax_enable_x64)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["(dtype('float32'),", "dtype('float32'))"] * 2 + ["False"], out
