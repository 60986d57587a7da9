"""Lane fields declared once, and the layout derived from them: a tree of per-lane leaves carried as
two arrays (the float leaves as the rows of one, the integer and boolean ones as the rows of an
int32 one), 0-d leaves (parameters shared by every lane) in two short vectors. A kernel call moves
four arrays instead of dozens of leaves, and the host keeps its lanes in the same arrays."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._model import State


class Field(NamedTuple):
    """A lane field, declared as the default of its NamedTuple field: its kind ("f": the run's
    float dtype, "state": five of them, "slots": a few of them, "i8", "i32", "bool") and its
    initial value (a constant, or a function of the run's start: Start)."""

    kind: str
    init: Any = 0.0


def field(kind: str, init: Any = 0.0) -> Any:
    """A Field, typed as whatever the NamedTuple field it declares holds."""
    return Field(kind, init)


class Start(NamedTuple):
    """What a lane's initial values are made of (host arrays, one entry per lane)."""

    x0: State  # the initial state's components
    n2: np.ndarray  # |x^(0)|^2
    inside: np.ndarray  # bool: |x^(0)| < eps
    n: int


_INT = {"i8": jnp.int8, "i32": jnp.int32, "bool": bool}


def dtypes_of(cls: Any, dtype, slots: int = 0) -> Any:
    """The tree of dtypes of the NamedTuple ``cls``, whose fields' defaults declare them (Field)."""
    f, spec = jnp.dtype(dtype), cls._field_defaults

    def one(field: Field) -> Any:
        if field.kind == "state":
            return State(*(f,) * 5)
        if field.kind == "slots":
            return (f,) * slots
        return jnp.dtype(_INT[field.kind]) if field.kind in _INT else f

    return cls(*(one(spec[name]) for name in cls._fields))


def initial_of(cls: Any, start: Start, dtype, given: dict[str, Any] | None = None, slots: int = 0) -> Any:
    """Host lanes of ``cls`` from their declarations (``given`` overrides a field's value)."""
    f, given, spec = np.dtype(dtype), given or {}, cls._field_defaults

    def one(name: str, field: Field) -> Any:
        value: Any = given[name] if name in given else field.init
        value = value(start) if callable(value) else value
        if field.kind == "state":
            return State(*(np.broadcast_to(a, (start.n,)).astype(f) for a in value))
        if field.kind == "slots":
            return tuple(np.full(start.n, value, f) for _ in range(slots))
        dt = np.dtype(_INT[field.kind]) if field.kind in _INT else f
        return np.broadcast_to(np.asarray(value), (start.n,)).astype(dt)

    return cls(*(one(name, spec[name]) for name in cls._fields))


def start_of(x0: np.ndarray, eps: np.ndarray) -> Start:
    with np.errstate(over="ignore", invalid="ignore"):  # a state too large to square fails at once
        n2 = (x0**2).sum(axis=1)
        inside = n2 < eps**2
    return Start(State(*(x0[:, i] for i in range(5))), n2, inside, x0.shape[0])


class Layout:
    """The rows of a tree of per-lane (or shared 0-d) leaves, and back."""

    def __init__(self, dtypes: Any, per_lane: Any):
        leaves, self.treedef = jax.tree_util.tree_flatten(dtypes)
        lanes = jax.tree_util.tree_leaves(per_lane)
        self.kinds = [
            (("f" if jnp.issubdtype(dt, jnp.floating) else "i") + ("" if pl else "s"), dt)
            for dt, pl in zip(leaves, lanes)
        ]
        self.n_f = sum(k == "f" for k, _ in self.kinds)
        self.n_i = sum(k == "i" for k, _ in self.kinds)
        self.n_fs = sum(k == "fs" for k, _ in self.kinds)
        self.n_is = sum(k == "is" for k, _ in self.kinds)

    def pack(self, tree: Any, fdtype) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Host side: (floats, ints, shared floats, shared ints) of a tree of numpy arrays."""
        leaves = jax.tree_util.tree_leaves(tree)

        def rows(kind, dtype):
            got = [np.asarray(a) for a, (k, _) in zip(leaves, self.kinds) if k == kind]
            shape = (len(got),) + (got[0].shape if got else ())
            return np.stack(got).astype(dtype) if got else np.zeros(shape, dtype)

        return rows("f", fdtype), rows("i", np.int32), rows("fs", fdtype), rows("is", np.int32)

    def unpack(self, rows_f, rows_i, shared_f, shared_i, cast: bool = True) -> Any:
        """The tree from its four arrays, each leaf a row (a view where ``cast`` is False: the
        host's lanes, written in place; True, inside a kernel: each leaf in its own dtype)."""
        at = {"f": 0, "i": 0, "fs": 0, "is": 0}
        src = {"f": rows_f, "i": rows_i, "fs": shared_f, "is": shared_i}
        leaves = []
        for kind, dt in self.kinds:
            v = src[kind][at[kind]]
            at[kind] += 1
            if cast and kind[0] == "i":
                v = v != 0 if dt == jnp.dtype(bool) else v.astype(dt)
            leaves.append(v)
        return jax.tree_util.tree_unflatten(self.treedef, leaves)

    def pack_device(self, tree: Any, fdtype) -> tuple[jax.Array, jax.Array]:
        """Device side (inside the kernel): (floats, ints) of a tree of per-lane arrays."""
        leaves = jax.tree_util.tree_leaves(tree)
        f = [a.astype(fdtype) for a, (k, _) in zip(leaves, self.kinds) if k == "f"]
        i = [a.astype(jnp.int32) for a, (k, _) in zip(leaves, self.kinds) if k == "i"]
        return jnp.stack(f), jnp.stack(i)


def lane_axes(tree: Any) -> Any:
    """vmap axes: 0 for per-lane leaves, None for shared (0-d) ones."""
    return jax.tree_util.tree_map(lambda a: None if a.ndim == 0 else 0, tree)


def blocks(body: Callable[[Any, Any], Any], lane: Any, c: Any, n_go, size: int) -> Any:
    """``body(lane_block, const_block)`` over the blocks of ``size`` lanes (the last axis) that
    hold one of the first ``n_go`` lanes (the host, or the kernel, puts the lanes to step first),
    written back: the kernels' one block loop. ``lane`` may carry extra per-lane outputs beside
    the lanes."""

    def block(b, lane):
        lb, cb = jax.tree_util.tree_map(
            lambda a: a if a.ndim == 0 else jax.lax.dynamic_slice_in_dim(a, b * size, size, axis=a.ndim - 1),
            (lane, c),
        )
        out = body(lb, cb)
        return jax.tree_util.tree_map(
            lambda a, v: jax.lax.dynamic_update_slice_in_dim(a, v, b * size, axis=a.ndim - 1), lane, out
        )

    return jax.lax.fori_loop(0, (n_go + size - 1) // size, block, lane)
