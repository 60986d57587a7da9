"""rsjax._runtime: the engine-only multi-output fusion option."""

from __future__ import annotations

import re

import jax
import jax.numpy as jnp
import pytest

from rsjax._engine._fusion import MOF_KEY, multi_output_fusion


def _two_outputs(a, b):
    return a + b, a * b


def _tuple_fusions(fn, *args):
    text = fn.lower(*args).compile().as_text()
    return len(re.findall(r"= \(f64\[64\]\{0\}, f64\[64\]\{0\}\) fusion\(", text))


def test_marked_compilations_fuse_their_outputs():
    if not multi_output_fusion():
        pytest.skip("this JAX's compile path is not the one the option is added to")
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
    before = jax.config.jax_compilation_cache_dir
    with pytest.warns(UserWarning, match="compilation cache: cannot use"):
        assert rsjax.enable_compilation_cache(str(blocker / "jax")) is None
    assert jax.config.jax_compilation_cache_dir == before
