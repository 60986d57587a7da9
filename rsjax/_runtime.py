# pyright: basic
"""Process-wide JAX set-up: one XLA CPU device per core, and the persistent compilation cache."""

from __future__ import annotations

import os


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity where the OS has one)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def use_all_cores(n: int | None = None) -> int:
    """Ask JAX for ``n`` CPU devices (default: the cores this process may use), so the engine's
    shard_map runs one loop per core.

    Must run before JAX creates its CPU backend (before the first array is made); afterwards it
    changes nothing and returns the devices that exist. Returns the number of devices.
    """
    import jax

    try:
        jax.config.update("jax_num_cpu_devices", int(n or usable_cores()))
    except RuntimeError:
        pass  # the backend already exists: keep what it has
    return len(jax.devices())


def enable_compilation_cache(path: str | None = None) -> str | None:
    """Keep compiled engines on disk (default ~/.cache/rsjax/jax, or $RSJAX_CACHE_DIR), so a second
    process with the same shapes and options skips XLA compilation. Returns the directory, or None
    where it cannot be created or written (a warning says so; everything still runs, compiling
    anew in each process)."""
    import warnings

    import jax

    path = (
        path
        or os.environ.get("RSJAX_CACHE_DIR")
        or os.path.join(os.path.expanduser("~"), ".cache", "rsjax", "jax")
    )
    try:
        os.makedirs(path, exist_ok=True)
        probe = os.path.join(path, f".probe-{os.getpid()}")
        with open(probe, "w"):
            pass
        os.remove(probe)
    except OSError as e:
        warnings.warn(
            f"compilation cache: cannot use {path!r} ({e.strerror or e}); set RSJAX_CACHE_DIR "
            "to a writable directory to keep compiled engines across runs",
            stacklevel=2,
        )
        return None
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    return path
