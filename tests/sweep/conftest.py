"""The sweep fault tests' shared set-up (test_plan.py, test_store_faults.py): one tiny sweep
throughout, 2 x 2 grid points (k_u, T) x 6 initial conditions = 24 trajectories in 3 chunks of 8,
so chunks split grid points and every chunk holds converged lanes; its finished store, copied by each
test that damages one.

The JAX persistent compilation cache is a temporary folder of each module (RSJAX_CACHE_DIR for the
subprocesses and Dask workers), filled by this process, so each engine shape compiles once there:
a module that wants it says ``pytestmark = pytest.mark.usefixtures("shared_cache")`` (the other
modules of this folder keep the run's cache that tests/conftest.py sets).
"""

from __future__ import annotations

import os
import shutil

import pytest
from helpers.faults import CFG

import rsjax
from rsjax._sweep import load_config, run_sweep


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    e = dict(os.environ)
    e["RSJAX_CACHE_DIR"] = str(tmp_path_factory.mktemp("jax_cache"))
    return e


@pytest.fixture(scope="module")
def shared_cache(env):
    """This process fills the subprocesses' and workers' cache; the setting is restored after."""
    import jax
    from jax.experimental.compilation_cache import compilation_cache as cc

    old = tuple(
        getattr(jax.config, k)
        for k in ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs")
    )
    cc.reset_cache()
    rsjax.enable_compilation_cache(env["RSJAX_CACHE_DIR"])
    yield
    cc.reset_cache()
    jax.config.update("jax_compilation_cache_dir", old[0])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", old[1])


@pytest.fixture(scope="module")
def config_path(tmp_path_factory):
    p = tmp_path_factory.mktemp("cfg") / "cfg.toml"
    p.write_text(CFG)
    return p


@pytest.fixture(scope="module")
def cfg(config_path):
    return load_config(str(config_path))


@pytest.fixture(scope="module")
def reference(cfg):
    """The undamaged, uninterrupted run, in memory."""
    return run_sweep(cfg)


@pytest.fixture(scope="module")
def finished(cfg, tmp_path_factory):
    """A finished store, copied by each test that damages one."""
    path = str(tmp_path_factory.mktemp("finished") / "s.chunks.zarr")
    run_sweep(cfg, store=path)
    return path


@pytest.fixture
def copy(finished, tmp_path):
    path = str(tmp_path / "s.chunks.zarr")
    shutil.copytree(finished, path)
    return path
