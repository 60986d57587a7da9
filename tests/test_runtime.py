"""rsjax._engine._fusion: the engine-only multi-output fusion option and its RSJAX_FUSION switch;
rsjax._runtime: the process set-up (the compilation cache)."""

from __future__ import annotations

import os
import re
import subprocess
import sys

import jax
import jax.numpy as jnp
import pytest

from rsjax._engine._fusion import FUSION_ENV, MOF_KEY, TESTED_JAX, multi_output_fusion

TESTED = tuple(int(x) for x in jax.__version__.split(".")[:2]) in TESTED_JAX


def _hook_or_fail():
    """On a JAX the hook lists as tested, a hook that does not install is a failure (the engine
    would silently lose its fusion); elsewhere the tests of the hook skip."""
    if multi_output_fusion():
        return
    if TESTED:
        pytest.fail(
            f"the fusion hook did not install on JAX {jax.__version__}, which TESTED_JAX lists "
            "(jax._src.compiler changed, or RSJAX_FUSION=off is set)"
        )
    pytest.skip(f"JAX {jax.__version__} is not in TESTED_JAX: the hook stays off by design")


def test_the_hook_installs_on_a_tested_jax():
    _hook_or_fail()
    from jax._src import compiler

    assert hasattr(compiler.get_compile_options, "__wrapped__")


def _two_outputs(a, b):
    return a + b, a * b


def _tuple_fusions(fn, *args):
    text = fn.lower(*args).compile().as_text()
    return len(re.findall(r"= \(f64\[64\]\{0\}, f64\[64\]\{0\}\) fusion\(", text))


def test_marked_compilations_fuse_their_outputs():
    _hook_or_fail()
    a = jnp.arange(64.0)
    assert _tuple_fusions(jax.jit(_two_outputs, compiler_options={MOF_KEY: True}), a, a) == 1
    # unmarked compilations keep XLA's default: one fusion per output
    assert _tuple_fusions(jax.jit(_two_outputs), a, a) == 0


def test_other_code_is_not_affected():
    # XLA aborts the process on sibling scatters under multi-output fusion; the option must stay
    # confined to marked compilations, so ordinary code like this keeps compiling
    multi_output_fusion()
    x, idx = jnp.arange(512.0), (jnp.arange(32) * 7) % 512
    a, b = jax.jit(lambda x, i: (x.at[i].set(1.0), (2 * x).at[i].set(3.0)))(x, idx)
    assert float(a[7]) == 1.0 and float(b[7]) == 3.0


def test_an_unusable_compilation_cache_is_a_warning_not_a_crash(tmp_path):
    """A cache path that cannot be a directory (a file here; HOME unset or a read-only disk alike):
    one warning, no cache, the run's own cache settings untouched (issue 16's optional cache)."""
    import rsjax

    blocker = tmp_path / "a-file"
    blocker.write_text("")
    before = getattr(jax.config, "jax_compilation_cache_dir")  # noqa: B009  (an option jax.config does not declare)
    with pytest.warns(UserWarning, match="compilation cache: cannot use"):
        assert rsjax.enable_compilation_cache(str(blocker / "jax")) is None
    assert getattr(jax.config, "jax_compilation_cache_dir") == before  # noqa: B009


def test_rsjax_fusion_off_leaves_jax_alone():
    """RSJAX_FUSION=off: the hook is not installed (JAX's get_compile_options stays its own) and the
    engine compiles without it ("barriers"); unset, the same process installs it."""
    code = (
        "from jax._src import compiler; before = compiler.get_compile_options; "
        "from rsjax._engine import fusion_mode; mode = fusion_mode(); "
        "print(mode, compiler.get_compile_options is before)"
    )
    env = {k: v for k, v in os.environ.items() if k != FUSION_ENV}
    off = subprocess.run(
        [sys.executable, "-c", code],
        env={**env, FUSION_ENV: "off"},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert off.returncode == 0, off.stderr
    assert off.stdout.split() == ["barriers", "True"], off.stdout
    if TESTED:
        on = subprocess.run(
            [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120
        )
        assert on.returncode == 0, on.stderr
        assert on.stdout.split() == ["multi-output", "False"], on.stdout


_FIRST_ANSWER = """
import jax, rsjax
hits = []
jax.monitoring.register_event_listener(
    lambda name, **kw: hits.append(name) if name == "/jax/compilation_cache/cache_hits" else None
)
sol = rsjax.simulate(rsjax.PAPER_X0, tf=150.0)
print(jax.config.jax_compilation_cache_dir or "none", len(hits), sol.status_names)
"""


def _first_answer(tmp_path, cache):
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")} | {"RSJAX_CACHE_DIR": cache}
    out = subprocess.run(
        [sys.executable, "-c", _FIRST_ANSWER],
        env=env,
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    where, hits, status = out.stdout.split()
    return where, int(hits), status


def test_the_api_keeps_compiled_engines_across_processes_by_default(tmp_path):
    """The engine's first build turns the persistent cache on (as the CLI does): a second process
    with the same shapes takes its engine programs from it; RSJAX_CACHE_DIR=off keeps it off."""
    cache = str(tmp_path / "cache")
    where, hits, status = _first_answer(tmp_path, cache)
    assert where == cache and status == "converged" and os.listdir(cache)
    where, hits_again, _ = _first_answer(tmp_path, cache)
    # the fast kernel at least, from disk (JAX keeps a program there once it took 0.5 s to compile)
    assert where == cache and hits == 0 and hits_again >= 1
    where, hits, _ = _first_answer(tmp_path, "off")
    assert where == "none" and hits == 0
