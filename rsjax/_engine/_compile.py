"""Compilation: each kernel (rsjax._engine._kernels) sharded over a mesh of local devices, at a fixed
capacity of lanes per device, compiled ahead of time once per configuration with the fusion hook's
options (rsjax._engine._fusion). A kernel is built the first time some lane needs it."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from . import _kernels
from ._config import SHARED, Const, EngineConfig, Lane
from ._fusion import MOF_KEY, multi_output_fusion, prefer_vector_width

# Lanes per device of each kernel, one size each, whatever the batch: a batch of a few trajectories
# costs the fast kernel no more than one block (padding lanes are never stepped), and larger sets of
# lanes are fed to a kernel in turns. A fast kernel that keeps stored states holds them for every
# lane of a segment, so it has a smaller size (it is a program of its own anyway).
FAST_SIZE = 4096
STORING_SIZE = 256
CAREFUL_SIZE = 256
LOCATE_SIZE = 256

KINDS = ("fast", "careful", "stiff", "locate", "locate_w")


def size_of(kind: str, cfg: EngineConfig) -> int:
    """A kernel's lanes per device."""
    if kind == "fast":
        return STORING_SIZE if cfg.store_every else FAST_SIZE
    return CAREFUL_SIZE if kind in ("careful", "stiff") else LOCATE_SIZE


def lane_dtypes(dtype) -> Lane:
    f, b = jnp.dtype(dtype), jnp.dtype(bool)
    from .._model import State
    return Lane(s=State(f, f, f, f, f), status=jnp.dtype(jnp.int8), hit_k=jnp.dtype(jnp.int32), n2max=f,
                peak_u=f, peak_v=f, effort=f, careful=b, hit_t0=f, hit_h=f, hit_w=b, w_used=b, prior=f,
                g_prev=f, d_prev=f)


def const_dtypes(dtype) -> Const:
    f = jnp.dtype(dtype)
    return Const(k_u=f, k_v=f, M=f, T=f, eps2=f, h=f, nsteps=jnp.dtype(jnp.int32), vmax=f)


class Kernel:
    """A compiled kernel and the shardings its arguments are placed with."""

    def __init__(self, compiled, lane_sharding, scalar_sharding, c_shared: bool):
        self.compiled = compiled
        self.lanes = lane_sharding
        self.scalar = scalar_sharding
        self.c_shared = c_shared

    def place(self, lane: Lane, c: Const):
        put = functools.partial(jax.device_put, device=self.lanes)
        lane = jax.tree_util.tree_map(put, lane)
        c = Const(*(jax.device_put(v, self.scalar if (self.c_shared and f in SHARED) else self.lanes)
                    for f, v in zip(Const._fields, c)))
        return lane, c

    def __call__(self, lane, c, *scalars):
        lane, c = self.place(lane, c)
        return self.compiled(lane, c, *(jax.device_put(s, self.scalar) for s in scalars))


_BUILT: list = []


@functools.lru_cache(maxsize=64)
def kernel(kind: str, cfg: EngineConfig, n_dev: int, size: int) -> Kernel:
    """The compiled ``kind`` kernel for cfg over n_dev devices, ``size`` lanes each."""
    _BUILT.append((kind, cfg, n_dev, size))
    mof = multi_output_fusion()
    cfg = dataclasses.replace(cfg, barriers=not mof)
    mesh = Mesh(np.array(jax.devices()[:n_dev]), ("lanes",))
    lanes, one = P("lanes"), P()
    c_specs = Const(*(one if cfg.shared and f in SHARED else lanes for f in Const._fields))
    lane_specs = jax.tree_util.tree_map(lambda _: lanes, lane_dtypes(cfg.dtype))
    n = n_dev * size
    i32, f = jnp.int32, jnp.dtype(cfg.dtype)
    store = P(None, None, "lanes")
    if kind == "fast":
        body, scalars = functools.partial(_kernels.fast, cfg), (i32, i32, i32, f)
        out_specs = (lane_specs, store)
    elif kind in ("careful", "stiff"):
        body, scalars = functools.partial(_kernels.careful, cfg, kind == "stiff"), (i32, i32, i32)
        out_specs = (lane_specs, store, lanes)
    else:
        body, scalars = functools.partial(_kernels.locate, cfg, kind == "locate_w"), (i32,)
        out_specs = _kernels.Located(P(None, "lanes"), lanes, lanes, lanes)
    fn = jax.shard_map(body, mesh=mesh, in_specs=(lane_specs, c_specs) + (one,) * len(scalars),
                       out_specs=out_specs, check_vma=False)
    options = {MOF_KEY: True} if mof else {}
    if prefer_vector_width():
        options["xla_cpu_prefer_vector_width"] = prefer_vector_width()
    lane_sh, one_sh = NamedSharding(mesh, lanes), NamedSharding(mesh, one)

    def aval(dt, spec):
        return jax.ShapeDtypeStruct(() if spec == one else (n,), dt,
                                    sharding=one_sh if spec == one else lane_sh)

    lane_av = jax.tree_util.tree_map(lambda dt: aval(dt, lanes), lane_dtypes(cfg.dtype))
    c_av = Const(*(aval(dt, sp) for dt, sp in zip(const_dtypes(cfg.dtype), c_specs)))
    sc_av = [aval(dt, one) for dt in scalars]
    jitted = jax.jit(fn, compiler_options=options or None)
    compiled = jitted.trace(lane_av, c_av, *sc_av).lower().compile()
    return Kernel(compiled, lane_sh, one_sh, cfg.shared)


def fusion_mode() -> str:
    """How the engine is compiled here: "multi-output" (XLA's multi-output fusion) or "barriers"."""
    return "multi-output" if multi_output_fusion() else "barriers"


def built() -> list:
    """The kernels this process has built, as (kind, lanes per device), in the order built."""
    return [(kind, size) for kind, _cfg, _n, size in _BUILT]


def compiles() -> int:
    """How many engine programs this process has built: each kernel is built once per EngineConfig,
    device count and size the first time a lane needs it; new parameter values, initial
    conditions, horizons, tolerances or batch sizes never build one."""
    return kernel.cache_info().misses
