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
    process with the same shapes and options skips XLA compilation (the engine turns it on by
    itself at its first compilation: see default_compilation_cache). Returns the directory, or None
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
    _recheck_cache()
    return path


def _recheck_cache() -> None:
    """JAX decides once per process whether its cache is used, at its first compilation: where that
    came before the directory was set (the user's own jit, say), it is asked again."""
    try:
        from jax._src import compilation_cache as cc

        if getattr(cc, "_cache_checked", False) and not getattr(cc, "_cache_used", True):
            cc.reset_cache()
    except ImportError:  # another JAX layout: the cache then starts with the next process
        pass


CACHE_ENV = "RSJAX_CACHE_DIR"  # a folder for the cache, or "off": never turn it on by default
_DEFAULT_TRIED: list[bool] = []


def default_compilation_cache() -> str | None:
    """The engine's first compilation in a process turns the persistent cache on (as the CLI does),
    unless JAX already has a cache directory (the user's own, or enable_compilation_cache's) or
    RSJAX_CACHE_DIR is "off". Returns the directory in use, or None."""
    import jax

    if _DEFAULT_TRIED:
        return getattr(jax.config, "jax_compilation_cache_dir", None) or None
    _DEFAULT_TRIED.append(True)
    if os.environ.get(CACHE_ENV, "").strip().lower() == "off":
        return None
    if getattr(jax.config, "jax_compilation_cache_dir", None):
        return getattr(jax.config, "jax_compilation_cache_dir", None)
    return enable_compilation_cache()
