"""Compilation: each kernel (rsjax._engine._kernels) sharded over a mesh of local devices, at a fixed
capacity of lanes per device, compiled ahead of time once per configuration with the fusion hook's
options (rsjax._engine._fusion). A kernel is built the first time some lane needs it."""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import threading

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
                g_prev=f, d_prev=f, s_prev=State(f, f, f, f, f), effort_prev=f)


def const_dtypes(dtype) -> Const:
    f = jnp.dtype(dtype)
    return Const(k_u=f, k_v=f, M=f, T=f, eps2=f, h=f, nsteps=jnp.dtype(jnp.int32), vmax=f)


class Layout:
    """A tree of per-lane leaves carried as two arrays, the float leaves as the rows of one and the
    integer and boolean ones as the rows of an int32 one (0-d leaves, parameters shared by every
    lane, ride separately): a kernel call moves a few arrays instead of dozens of leaves."""

    def __init__(self, dtypes, per_lane):
        leaves, self.treedef = jax.tree_util.tree_flatten(dtypes)
        lanes = jax.tree_util.tree_leaves(per_lane)
        self.kinds = [("s" if not pl else "f" if jnp.issubdtype(dt, jnp.floating) else "i", dt)
                      for dt, pl in zip(leaves, lanes)]
        self.n_f = sum(k == "f" for k, _ in self.kinds)
        self.n_i = sum(k == "i" for k, _ in self.kinds)

    def pack(self, tree, fdtype):
        """Host side: (floats, ints, shared) of a tree of numpy arrays."""
        leaves = jax.tree_util.tree_leaves(tree)
        f = [a for a, (k, _) in zip(leaves, self.kinds) if k == "f"]
        i = [a for a, (k, _) in zip(leaves, self.kinds) if k == "i"]
        shared = [a for a, (k, _) in zip(leaves, self.kinds) if k == "s"]
        return np.stack(f).astype(fdtype, copy=False), np.stack(i).astype(np.int32, copy=False), shared

    def unpack(self, F, I, shared):
        """Either side: the tree back from (floats, ints, shared)."""
        fi = ii = si = 0
        leaves = []
        for kind, dt in self.kinds:
            if kind == "f":
                leaves.append(F[fi])
                fi += 1
            elif kind == "i":
                leaves.append(I[ii] != 0 if dt == jnp.dtype(bool) else I[ii].astype(dt))
                ii += 1
            else:
                leaves.append(shared[si])
                si += 1
        return jax.tree_util.tree_unflatten(self.treedef, leaves)

    def pack_device(self, tree, fdtype):
        """Device side (inside the kernel): (floats, ints) of a tree of per-lane arrays."""
        leaves = jax.tree_util.tree_leaves(tree)
        f = [a.astype(fdtype) for a, (k, _) in zip(leaves, self.kinds) if k == "f"]
        i = [a.astype(jnp.int32) for a, (k, _) in zip(leaves, self.kinds) if k == "i"]
        return jnp.stack(f), jnp.stack(i)


class Kernel:
    """A compiled kernel: host lanes in, host arrays out. ``__call__(lane, c, *scalars)`` takes
    numpy trees in the kernel's layout (``size`` lanes per device) and returns (lane, *rest) for the
    stepping kernels, a Located for locate, as numpy arrays."""

    def __init__(self, compiled, layout: Layout, out_layout: Layout | None, fdtype, shardings):
        self.compiled, self.layout, self.out_layout, self.fdtype = compiled, layout, out_layout, fdtype
        self.rows, self.scalar = shardings

    def __call__(self, lane, c, *scalars):
        F, I, shared = self.layout.pack((lane, c), self.fdtype)
        args = [jax.device_put(F, self.rows), jax.device_put(I, self.rows)]
        args += [jax.device_put(a, self.scalar) for a in list(shared) + list(scalars)]
        out = self.compiled(*args)
        if self.out_layout is None:
            return jax.tree_util.tree_map(np.asarray, out)
        (Fo, Io), rest = out[0], out[1:]
        lane = self.out_layout.unpack(np.asarray(Fo), np.asarray(Io), [])
        return (lane,) + tuple(np.asarray(r) for r in rest)


_BUILT: list = []
_FUTURES: dict = {}
_LOCK = threading.Lock()
# Builds run on this pool, so the scheduler can ask for a kernel it will need soon (prefetch) and
# go on stepping while XLA compiles it (the compiler releases the GIL).
_POOL = concurrent.futures.ThreadPoolExecutor(max_workers=2, thread_name_prefix="rsjax-compile")


def _future(kind: str, cfg: EngineConfig, n_dev: int, size: int):
    key = (kind, cfg, n_dev, size)
    with _LOCK:
        fut = _FUTURES.get(key)
        if fut is None:
            _BUILT.append(key)
            fut = _FUTURES[key] = _POOL.submit(build, *key)
    return fut


def kernel(kind: str, cfg: EngineConfig, n_dev: int, size: int) -> Kernel:
    """The compiled ``kind`` kernel for cfg over n_dev devices, ``size`` lanes each: built the first
    time it is asked for (or prefetched), once."""
    return _future(kind, cfg, n_dev, size).result()


def prefetch(kind: str, cfg: EngineConfig, n_dev: int, size: int) -> None:
    """Start building a kernel in the background (where it is not built yet), for a lane that will
    need it soon: its compilation overlaps the work that goes on meanwhile."""
    _future(kind, cfg, n_dev, size)


def build(kind: str, cfg: EngineConfig, n_dev: int, size: int) -> Kernel:
    """Compile the ``kind`` kernel for cfg over n_dev devices, ``size`` lanes each (uncached)."""
    mof = multi_output_fusion()
    cfg = dataclasses.replace(cfg, barriers=not mof)
    mesh = Mesh(np.array(jax.devices()[:n_dev]), ("lanes",))
    fdtype = jnp.dtype(cfg.dtype)
    lane_dt = lane_dtypes(cfg.dtype)
    every = jax.tree_util.tree_map(lambda _: True, lane_dt)
    c_per_lane = Const(*(not (cfg.shared and f in SHARED) for f in Const._fields))
    layout = Layout((lane_dt, const_dtypes(cfg.dtype)), (every, c_per_lane))
    out_layout = Layout(lane_dt, every)
    n_shared = sum(k == "s" for k, _ in layout.kinds)
    i32 = jnp.int32
    scalars = {"fast": (i32, i32, i32, fdtype), "careful": (i32, i32, i32), "stiff": (i32, i32, i32)}.get(
        kind, (i32,))
    if kind == "fast":
        body = functools.partial(_kernels.fast, cfg)
    elif kind in ("careful", "stiff"):
        body = functools.partial(_kernels.careful, cfg, kind == "stiff")
    else:
        body = functools.partial(_kernels.locate, cfg, kind == "locate_w")
        out_layout = None

    def packed(F, I, *rest):
        lane, c = layout.unpack(F, I, rest[:n_shared])
        out = body(lane, c, *rest[n_shared:])
        if out_layout is None:
            return out
        return (out_layout.pack_device(out[0], fdtype),) + tuple(out[1:])

    rows, lanes, one = P(None, "lanes"), P("lanes"), P()
    store = P(None, None, "lanes")
    out_specs = (_kernels.Located(rows, lanes, lanes, lanes) if out_layout is None else
                 ((rows, rows), store) + ((lanes,) if kind in ("careful", "stiff") else ()))
    fn = jax.shard_map(packed, mesh=mesh, in_specs=(rows, rows) + (one,) * (n_shared + len(scalars)),
                       out_specs=out_specs, check_vma=False)
    options = {MOF_KEY: True} if mof else {}
    if prefer_vector_width():
        options["xla_cpu_prefer_vector_width"] = prefer_vector_width()
    sh = NamedSharding(mesh, rows), NamedSharding(mesh, one)
    n = n_dev * size
    shared_dt = [dt for k, dt in layout.kinds if k == "s"]
    avals = [jax.ShapeDtypeStruct((layout.n_f, n), fdtype, sharding=sh[0]),
             jax.ShapeDtypeStruct((layout.n_i, n), jnp.int32, sharding=sh[0])]
    avals += [jax.ShapeDtypeStruct((), dt, sharding=sh[1]) for dt in shared_dt + list(scalars)]
    compiled = jax.jit(fn, compiler_options=options or None).trace(*avals).lower().compile()
    return Kernel(compiled, layout, out_layout, fdtype, sh)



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
    return len(_BUILT)
