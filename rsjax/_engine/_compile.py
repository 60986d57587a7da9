"""Compilation: every kernel of every stepper (registered here as a KernelSpec) sharded over a mesh of
local devices, at a fixed capacity of lanes per device, compiled ahead of time once per
configuration and capacity with the fusion hook's options (rsjax._engine._fusion). A kernel is
built the first time some lane needs it (or prefetched on the pool, so compilation overlaps work)."""

from __future__ import annotations

import concurrent.futures
import dataclasses
import threading
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from .._runtime import default_compilation_cache
from ._config import EngineConfig
from ._fusion import MOF_KEY, SMALL_LOOP_KEY, multi_output_fusion, prefer_vector_width
from ._layout import Layout


class KernelSpec(NamedTuple):
    """A kernel as data. ``body(cfg, lane, const, *int_scalars, *float_scalars)`` is one device's
    loop; ``layouts(cfg)`` gives the (input (lane, const), output lane) layouts; the call's own
    scalars follow the shared parameters; ``extras``: how many per-lane outputs follow the lanes
    (``located(rows, lanes)``: the body returns its own tree of per-lane outputs instead of lanes,
    whose partition specs this gives from those of a (rows, lanes) array and a (lanes,) one);
    ``size(cfg, lanes)``: its capacity of lanes per device for a call of ``lanes`` lanes each;
    ``light``: compiled at a lower LLVM optimisation level (a kernel that runs once per lane)."""

    body: Callable[..., Any]
    layouts: Callable[[EngineConfig], tuple[Layout, Layout]]
    size: Callable[[EngineConfig, int | None], int]
    f_sc: int = 0
    i_sc: int = 0
    extras: int = 0
    store: bool = False
    located: Any = None
    light: bool = False


KERNELS: dict[str, KernelSpec] = {}


def register(kind: str, spec: KernelSpec) -> None:
    KERNELS[kind] = spec


def size_of(kind: str, cfg: EngineConfig, lanes: int | None = None) -> int:
    """A kernel's lanes per device for a call of ``lanes`` lanes per device (None: its largest)."""
    return KERNELS[kind].size(cfg, lanes)


class Kernel:
    """A compiled kernel. ``__call__(F, N, SF, SI, fscalars, iscalars)``: the host's four arrays of
    (lane, const) in the kernel's layout (``size`` lanes per device) and the call's own scalars;
    returns the lanes' (F, N) and the kernel's other outputs, or its located tree, as numpy."""

    def __init__(self, compiled: Any, located: bool):
        self.compiled, self.located = compiled, located

    def __call__(self, F, N, SF, SI, fscalars=(), iscalars=()) -> Any:
        SF = np.concatenate([SF, np.asarray(fscalars, F.dtype)])
        SI = np.concatenate([SI, np.asarray(iscalars, np.int32)])
        with jax.enable_x64(True):
            # the program places the host arrays by its own input shardings: one call into JAX's
            # C++ path instead of four device_puts, a cost that a small batch pays every segment
            out = self.compiled(F, N, SF, SI)
        if self.located:
            return jax.tree_util.tree_map(np.asarray, out)
        (Fo, No), rest = out[0], out[1:]
        return (np.asarray(Fo), np.asarray(No)) + tuple(np.asarray(r) for r in rest)


_BUILT: list = []
_SECONDS: dict = {}  # each build's wall time (compile_times)
_FUTURES: dict = {}
_LOCK = threading.Lock()
# Builds run on this pool, so the driver can ask for a kernel it will need soon (prefetch) and go on
# stepping while XLA compiles it (the compiler releases the GIL).
_POOL = concurrent.futures.ThreadPoolExecutor(max_workers=2, thread_name_prefix="rsjax-compile")


def _future(kind: str, cfg: EngineConfig, n_dev: int, size: int) -> concurrent.futures.Future:
    key = (kind, cfg, n_dev, size)
    with _LOCK:
        fut = _FUTURES.get(key)
        if fut is None:
            if not _BUILT:  # the first build of the process: the persistent cache, as the CLI has it
                default_compilation_cache()
            _BUILT.append(key)
            fut = _FUTURES[key] = _POOL.submit(_timed, *key)
    return fut


def _timed(kind: str, cfg: EngineConfig, n_dev: int, size: int) -> Kernel:
    t0 = time.perf_counter()
    out = build(kind, cfg, n_dev, size)
    _SECONDS[(kind, cfg, n_dev, size)] = time.perf_counter() - t0
    return out


def kernel(kind: str, cfg: EngineConfig, n_dev: int, size: int) -> Kernel:
    """The compiled ``kind`` kernel for cfg over n_dev devices, ``size`` lanes each: built the first
    time it is asked for (or prefetched), once."""
    return _future(kind, cfg, n_dev, size).result()


def prefetch(kind: str, cfg: EngineConfig, n_dev: int, size: int) -> None:
    """Start building a kernel in the background (where it is not built yet), for a lane that will
    need it soon: its compilation overlaps the work that goes on meanwhile."""
    _future(kind, cfg, n_dev, size)


def _options(spec: KernelSpec) -> dict[str, Any]:
    mof = multi_output_fusion()
    options: dict[str, Any] = {MOF_KEY: True, SMALL_LOOP_KEY: True} if mof else {}
    if prefer_vector_width():
        options["xla_cpu_prefer_vector_width"] = prefer_vector_width()
    if spec.light:
        # a kernel run once per lane: without LLVM's optimisations it compiles in half the time,
        # and its run time stays a small part of a call's (rsjax bench: compile_s and seconds)
        options["xla_backend_optimization_level"] = 0
    return options


def _out_specs(spec: KernelSpec) -> Any:
    rows, lanes = P(None, "lanes"), P("lanes")
    if spec.located is not None:
        return spec.located(rows, lanes)
    store = (P(None, None, "lanes"),) if spec.store else ()
    return ((rows, rows),) + store + (lanes,) * spec.extras


def build(kind: str, cfg: EngineConfig, n_dev: int, size: int) -> Kernel:
    """Compile the ``kind`` kernel for cfg over n_dev devices, ``size`` lanes each (uncached)."""
    spec = KERNELS[kind]
    cfg = dataclasses.replace(cfg, barriers=not multi_output_fusion())
    mesh = Mesh(np.array(jax.devices()[:n_dev]), ("lanes",))
    fdtype = jnp.dtype(cfg.dtype)
    in_layout, out_layout = spec.layouts(cfg)
    n_fs, n_is = in_layout.n_fs, in_layout.n_is

    def packed(F, N, SF, SI):
        lane, c = in_layout.unpack(F, N, SF[:n_fs], SI[:n_is])
        iscal = [SI[n_is + j] for j in range(spec.i_sc)]
        fscal = [SF[n_fs + j] for j in range(spec.f_sc)]
        out = spec.body(cfg, lane, c, *iscal, *fscal)
        if spec.located is not None:
            return out
        return (out_layout.pack_device(out[0], fdtype),) + tuple(out[1:])

    rows, one = P(None, "lanes"), P()
    fn = jax.shard_map(
        packed, mesh=mesh, in_specs=(rows, rows, one, one), out_specs=_out_specs(spec), check_vma=False
    )
    sh = NamedSharding(mesh, rows), NamedSharding(mesh, one)
    n = n_dev * size
    with jax.enable_x64(True):
        avals = [
            jax.ShapeDtypeStruct((in_layout.n_f, n), fdtype, sharding=sh[0]),
            jax.ShapeDtypeStruct((in_layout.n_i, n), jnp.int32, sharding=sh[0]),
            jax.ShapeDtypeStruct((n_fs + spec.f_sc,), fdtype, sharding=sh[1]),
            jax.ShapeDtypeStruct((n_is + spec.i_sc,), jnp.int32, sharding=sh[1]),
        ]
        options = _options(spec)
        compiled = jax.jit(fn, compiler_options=options or None).trace(*avals).lower().compile()
    return Kernel(compiled, spec.located is not None)


def fusion_mode() -> str:
    """How the engine is compiled here: "multi-output" (XLA's multi-output fusion) or "barriers"."""
    return "multi-output" if multi_output_fusion() else "barriers"


def built() -> list:
    """The kernels this process has built, as (kind, lanes per device), in the order built."""
    return [(kind, size) for kind, _cfg, _n, size in _BUILT]


def compile_times() -> list[tuple[str, int, float]]:
    """(kind, lanes per device, seconds) of each kernel this process has built, in the order built
    (a build from the persistent cache takes a fraction of a compilation's time)."""
    return [(k[0], k[3], round(_SECONDS[k], 3)) for k in _BUILT if k in _SECONDS]


def compiles() -> int:
    """How many engine programs this process has built: each kernel is built once per EngineConfig,
    device count and size the first time a lane needs it; new parameter values, initial
    conditions, horizons, tolerances or batch sizes never build one."""
    return len(_BUILT)
