"""Compilation: each kernel (rsjax._engine._kernels) sharded over a mesh of local devices, at a fixed
capacity of lanes per device (one of a few for the fast kernel), compiled ahead of time once per
configuration and capacity with the fusion hook's options (rsjax._engine._fusion). A kernel is built
the first time some lane needs it."""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import threading

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from .._model import State
from . import _kernels
from ._config import SHARED, Const, EngineConfig, Lane
from ._fusion import MOF_KEY, SMALL_LOOP_KEY, multi_output_fusion, prefer_vector_width

# Lanes per device of each kernel, a few sizes for the fast kernel and one for each other, whatever
# the batch: larger sets of lanes are fed to a kernel in turns, and each segment the fast kernel of
# the smallest size that holds the lanes still running is called (built the first time a segment
# needs it), so a small batch, or the last lanes of a large one, move and step no more than they
# fill: a block steps all its lanes every step, so the fast kernel's blocks are no larger than its
# size. A fast kernel that keeps stored states holds them for every lane of a segment, so it has one
# small size (it is a program of its own anyway).
FAST_SIZES = (128, 512, 4096)
STORING_SIZE = 128
CAREFUL_SIZE = 256
LOCATE_SIZE = 256


def size_of(kind: str, cfg: EngineConfig, lanes: int | None = None) -> int:
    """A kernel's lanes per device: for the fast kernel, the smallest of its sizes that holds
    ``lanes`` lanes per device (the largest where ``lanes`` is None or more)."""
    if kind == "fast":
        if cfg.store_every:
            return STORING_SIZE
        return next((s for s in FAST_SIZES if lanes is not None and lanes <= s), FAST_SIZES[-1])
    return CAREFUL_SIZE if kind in ("careful", "stiff") else LOCATE_SIZE


def lane_dtypes(dtype) -> Lane:
    f, b = jnp.dtype(dtype), jnp.dtype(bool)
    return Lane(
        s=State(f, f, f, f, f),
        status=jnp.dtype(jnp.int8),
        hit_k=jnp.dtype(jnp.int32),
        n2max=f,
        peak_u=f,
        peak_v=f,
        effort=f,
        careful=b,
        hit_t0=f,
        hit_h=f,
        hit_w=b,
        w_used=b,
        prior=f,
        g_prev=f,
        d_prev=f,
        s_prev=State(f, f, f, f, f),
        effort_prev=f,
    )


def const_dtypes(dtype) -> Const:
    f = jnp.dtype(dtype)
    return Const(k_u=f, k_v=f, M=f, T=f, eps2=f, h=f, nsteps=jnp.dtype(jnp.int32), vmax=f)


class Layout:
    """A tree of per-lane leaves carried as two arrays, the float leaves as the rows of one and the
    integer and boolean ones as the rows of an int32 one; 0-d leaves (parameters shared by every
    lane) ride in two short vectors, floats and ints. A kernel call moves four arrays instead of
    dozens of leaves, and the host keeps its lanes in the same two arrays."""

    def __init__(self, dtypes, per_lane):
        leaves, self.treedef = jax.tree_util.tree_flatten(dtypes)
        lanes = jax.tree_util.tree_leaves(per_lane)
        self.kinds = [
            (("f" if jnp.issubdtype(dt, jnp.floating) else "i") + ("" if pl else "s"), dt)
            for dt, pl in zip(leaves, lanes)
        ]
        self.n_f = sum(k == "f" for k, _ in self.kinds)
        self.n_i = sum(k == "i" for k, _ in self.kinds)

    def pack(self, tree, fdtype):
        """Host side: (floats, ints, shared floats, shared ints) of a tree of numpy arrays."""
        leaves = jax.tree_util.tree_leaves(tree)

        def rows(kind, dtype):
            got = [np.asarray(a) for a, (k, _) in zip(leaves, self.kinds) if k == kind]
            shape = (len(got),) + (got[0].shape if got else ())
            return np.stack(got).astype(dtype) if got else np.zeros(shape, dtype)

        return rows("f", fdtype), rows("i", np.int32), rows("fs", fdtype), rows("is", np.int32)

    def unpack(self, F, N, SF, SI, cast: bool = True):
        """The tree from its four arrays, each leaf a row (a view where ``cast`` is False: the
        host's lanes, written in place; True, inside a kernel: each leaf in its own dtype)."""
        at = {"f": 0, "i": 0, "fs": 0, "is": 0}
        src = {"f": F, "i": N, "fs": SF, "is": SI}
        leaves = []
        for kind, dt in self.kinds:
            v = src[kind][at[kind]]
            at[kind] += 1
            if cast and kind[0] == "i":
                v = v != 0 if dt == jnp.dtype(bool) else v.astype(dt)
            leaves.append(v)
        return jax.tree_util.tree_unflatten(self.treedef, leaves)

    def pack_device(self, tree, fdtype):
        """Device side (inside the kernel): (floats, ints) of a tree of per-lane arrays."""
        leaves = jax.tree_util.tree_leaves(tree)
        f = [a.astype(fdtype) for a, (k, _) in zip(leaves, self.kinds) if k == "f"]
        i = [a.astype(jnp.int32) for a, (k, _) in zip(leaves, self.kinds) if k == "i"]
        return jnp.stack(f), jnp.stack(i)


@functools.lru_cache(maxsize=64)
def layout(cfg: EngineConfig) -> tuple:
    """(the kernels' input layout of (lane, const), the output layout of a lane) for cfg: the rows
    of a lane come first in both, so a kernel's output rows are the first rows of its input."""
    lane_dt = lane_dtypes(cfg.dtype)
    every = jax.tree_util.tree_map(lambda _: True, lane_dt)
    c_per_lane = Const(*(not (cfg.shared and f in SHARED) for f in Const._fields))
    return Layout((lane_dt, const_dtypes(cfg.dtype)), (every, c_per_lane)), Layout(lane_dt, every)


class Kernel:
    """A compiled kernel. ``__call__(F, N, SF, SI, fscalars, iscalars)``: the host's four arrays of
    (lane, const) in the kernel's layout (``size`` lanes per device) and the call's own scalars;
    returns the lanes' (F, N) and the kernel's other outputs for a stepping kernel, a Located for
    locate, as numpy arrays."""

    def __init__(self, compiled, located: bool):
        self.compiled, self.located = compiled, located

    def __call__(self, F, N, SF, SI, fscalars=(), iscalars=()):
        fdtype = F.dtype
        SF = np.concatenate([SF, np.asarray(fscalars, fdtype)])
        SI = np.concatenate([SI, np.asarray(iscalars, np.int32)])
        # the program places the host arrays by its own input shardings: one call into JAX's C++
        # path instead of four device_puts, a cost that a small batch pays every segment
        out = self.compiled(F, N, SF, SI)
        if self.located:
            return jax.tree_util.tree_map(np.asarray, out)
        (Fo, No), rest = out[0], out[1:]
        return (np.asarray(Fo), np.asarray(No)) + tuple(np.asarray(r) for r in rest)


_BUILT: list = []
_FUTURES: dict = {}
_LOCK = threading.Lock()
# Builds run on this pool, so the scheduler can ask for a kernel it will need soon (prefetch) and
# go on stepping while XLA compiles it (the compiler releases the GIL).
_POOL = concurrent.futures.ThreadPoolExecutor(max_workers=2, thread_name_prefix="rsjax-compile")


def _future(kind: str, cfg, n_dev: int, size: int, builder=None):
    key = (kind, cfg, n_dev, size)
    with _LOCK:
        fut = _FUTURES.get(key)
        if fut is None:
            _BUILT.append(key)
            fut = _FUTURES[key] = _POOL.submit(builder or build, *key)
    return fut


def kernel(kind: str, cfg, n_dev: int, size: int, builder=None) -> Kernel:
    """The compiled ``kind`` kernel for cfg over n_dev devices, ``size`` lanes each: built the first
    time it is asked for (or prefetched), once. ``builder(kind, cfg, n_dev, size)`` compiles it
    (default: build, for the fixed-step kernels)."""
    return _future(kind, cfg, n_dev, size, builder).result()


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
    in_layout, out_layout = layout(cfg)
    n_fs = sum(k == "fs" for k, _ in in_layout.kinds)
    n_is = sum(k == "is" for k, _ in in_layout.kinds)
    # the call's own scalars, after the shared parameters: (floats, ints)
    f_sc, i_sc = {"fast": (1, 3), "careful": (0, 3), "stiff": (0, 3)}.get(kind, (0, 1))
    if kind == "fast":
        body = functools.partial(_kernels.fast, cfg)
    elif kind in ("careful", "stiff"):
        body = functools.partial(_kernels.careful, cfg, kind == "stiff")
    else:
        body = functools.partial(_kernels.locate, cfg, kind == "locate_w")

    def packed(F, N, SF, SI):
        lane, c = in_layout.unpack(F, N, SF[:n_fs], SI[:n_is])
        iscal = [SI[n_is + j] for j in range(i_sc)]
        fscal = [SF[n_fs + j] for j in range(f_sc)]
        out = body(lane, c, *iscal, *fscal)
        if kind.startswith("locate"):
            return out
        return (out_layout.pack_device(out[0], fdtype),) + tuple(out[1:])

    rows, lanes, one = P(None, "lanes"), P("lanes"), P()
    store = P(None, None, "lanes")
    out_specs = (
        _kernels.Located(rows, lanes, lanes, lanes)
        if kind.startswith("locate")
        else ((rows, rows), store) + ((lanes,) if kind in ("careful", "stiff") else ())
    )
    fn = jax.shard_map(
        packed, mesh=mesh, in_specs=(rows, rows, one, one), out_specs=out_specs, check_vma=False
    )
    options = {MOF_KEY: True, SMALL_LOOP_KEY: True} if mof else {}
    if prefer_vector_width():
        options["xla_cpu_prefer_vector_width"] = prefer_vector_width()
    sh = NamedSharding(mesh, rows), NamedSharding(mesh, one)
    n = n_dev * size
    avals = [
        jax.ShapeDtypeStruct((in_layout.n_f, n), fdtype, sharding=sh[0]),
        jax.ShapeDtypeStruct((in_layout.n_i, n), jnp.int32, sharding=sh[0]),
        jax.ShapeDtypeStruct((n_fs + f_sc,), fdtype, sharding=sh[1]),
        jax.ShapeDtypeStruct((n_is + i_sc,), jnp.int32, sharding=sh[1]),
    ]
    compiled = jax.jit(fn, compiler_options=options or None).trace(*avals).lower().compile()
    return Kernel(compiled, kind.startswith("locate"))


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
