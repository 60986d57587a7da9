"""Every input check, in one place. Each runs on host values, before anything is compiled, and raises
ValueError whose message starts with the name of the parameter ("tf: must be ..."): the CLI maps
that name to its flag, and a TOML key path ("run.tf") is a name too.

Numbers are real numbers: bools, strings, complex values, datetimes and masked arrays are refused,
never converted (a masked array's mask would be ignored, an imaginary part dropped).
"""

from __future__ import annotations

import numbers
import os
import uuid

import numpy as np

from ._params import MIN_STEPS_PER_PERIOD, Params, params as make_params

MAX_STEPS = 2**31 - 2   # the engine counts steps in int32


def real(name: str, value) -> np.ndarray:
    """``value`` as a float64 array of real numbers (not yet checked finite)."""
    if np.ma.isMaskedArray(value):
        raise ValueError(f"{name}: masked arrays are not accepted (fill or compress them first)")
    if isinstance(value, (bool, np.bool_, str, bytes)):
        raise ValueError(f"{name}: must be a number, got {value!r}")
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: must be a number or an array of numbers, got {value!r}") from None
    if arr.dtype.kind not in "iuf":
        what = {"b": "booleans", "c": "complex numbers", "M": "datetimes", "m": "time deltas",
                "U": "strings", "S": "strings"}.get(arr.dtype.kind, f"dtype {arr.dtype}")
        if arr.dtype.kind == "O":
            what = "a ragged or mixed sequence" if arr.ndim else f"{type(value).__name__}"
        raise ValueError(f"{name}: must be real numbers, got {what}")
    return arr.astype(np.float64)


def positive(name: str, value) -> np.ndarray:
    """A float64 array whose every entry is a finite positive number."""
    arr = real(name, value)
    if arr.size == 0:
        raise ValueError(f"{name}: is empty")
    bad = ~np.isfinite(arr) | (arr <= 0)
    if bad.any():
        first = arr.reshape(-1)[np.flatnonzero(bad.reshape(-1))[0]]
        raise ValueError(f"{name}: must be positive and finite, got {float(first):g}")
    return arr


def positive_scalar(name: str, value) -> float:
    """A single finite positive number."""
    arr = positive(name, value)
    if arr.size != 1:
        raise ValueError(f"{name}: must be a single number, got an array of shape {arr.shape}")
    return float(arr.reshape(-1)[0])


def number_in(name: str, value, lo: float, hi: float, *, lo_open=False, hi_open=True) -> float:
    """A single real number in the interval from lo to hi (ends open or closed as asked)."""
    arr = real(name, value)
    if arr.size != 1:
        raise ValueError(f"{name}: must be a single number, got an array of shape {arr.shape}")
    v = float(arr.reshape(-1)[0])
    ok = np.isfinite(v) and (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)
    if not ok:
        raise ValueError(f"{name}: must be a number in {'(' if lo_open else '['}{lo:g}, {hi:g}"
                         f"{')' if hi_open else ']'}, got {value!r}")
    return v


def integer(name: str, value, minimum: int = 1, maximum: int | None = None) -> int:
    """An integer (not a bool, not a float) of at least ``minimum``."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
        raise ValueError(f"{name}: must be an integer, got {value!r}")
    v = int(value)
    if v < minimum:
        kind = "a positive integer" if minimum == 1 else f"an integer >= {minimum}"
        raise ValueError(f"{name}: must be {kind}, got {v}")
    if maximum is not None and v > maximum:
        raise ValueError(f"{name}: must be at most {maximum}, got {v}")
    return v


def boolean(name: str, value) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name}: must be true or false, got {value!r}")
    return bool(value)


def choice(name: str, value, options) -> str:
    if not isinstance(value, str) or value not in options:
        raise ValueError(f"{name}: must be one of {', '.join(map(str, options))}, got {value!r}")
    return value


def initial_state(x0, kind: str = "batch", name: str = "initial_state") -> np.ndarray:
    """Finite initial conditions as float64. kind "batch": shape (..., 5) with any batch shape;
    "list": (5,) or (N, 5), returned as (N, 5); "one": exactly (5,)."""
    arr = real(name, x0)
    want = {"batch": "(..., 5)", "list": "(5,) or (N, 5)", "one": "(5,)"}[kind]
    if arr.ndim == 0 or arr.shape[-1] != 5 or (kind == "list" and arr.ndim > 2) or (
            kind == "one" and arr.ndim != 1):
        raise ValueError(f"{name}: must have shape {want}, got {arr.shape}")
    if arr.size == 0:
        raise ValueError(f"{name}: is empty")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains NaN or infinite values")
    return arr[None] if kind == "list" and arr.ndim == 1 else arr


def params(p, *, scalar: bool = False) -> Params:
    """Every field of ``p`` positive and finite; a Params of float64 arrays whose shapes broadcast,
    or (``scalar``) of Python floats. None stands for the paper's values."""
    if p is None:
        p = make_params()
    if not isinstance(p, Params):
        raise ValueError(f"params: expected rsjax.Params, got {type(p).__name__}")
    if scalar:
        return Params(*(positive_scalar(n, getattr(p, n)) for n in Params._fields))
    out = Params(*(positive(name, getattr(p, name)) for name in Params._fields))
    try:
        np.broadcast_shapes(*(a.shape for a in out))
    except ValueError:
        shapes = ", ".join(f"{n}{a.shape}" for n, a in zip(Params._fields, out))
        raise ValueError(f"params: shapes do not broadcast: {shapes}") from None
    return out


def times(tf, dt, T) -> tuple[float, float]:
    """The horizon ``tf`` and step ``dt`` against the (array of) periods ``T``: dt small against the
    shortest T, and few enough steps to tf for the engine's int32 step counter."""
    tf, dt = positive_scalar("tf", tf), positive_scalar("dt", dt)
    t_min = float(np.min(T))
    if dt > t_min / MIN_STEPS_PER_PERIOD:
        raise ValueError(
            f"dt: {dt:g} is not small against the period T={t_min:g}; "
            f"use dt <= T/{MIN_STEPS_PER_PERIOD} = {t_min / MIN_STEPS_PER_PERIOD:g}"
        )
    step_count(tf, dt)
    return tf, dt


def step_count(tf: float, h: float, name: str = "tf") -> None:
    """The engine counts steps in int32: tf / h must stay below 2^31."""
    if tf / h > MAX_STEPS:
        raise ValueError(f"{name}: {tf:g} s at a step of {h:g} s needs more than 2^31 steps")


def step(dt, tol) -> float | None:
    """dt or tol, as simulate takes them: not both, and tol a positive number; returns tol (a
    float, or None)."""
    if tol is None:
        return None
    if dt is not None:
        raise ValueError("dt: give dt or tol, not both")
    return positive_scalar("tol", tol)


def writable(path, name: str, directory: bool = False) -> str:
    """Fail now, not after hours of computing, if the file ``path`` cannot be created: make its
    parent and create and remove a probe file there (os.access says yes to root on a read-only
    file system). An existing directory is refused unless ``directory`` (a Zarr store) or the path
    ends in .zarr."""
    if not isinstance(path, (str, os.PathLike)):
        raise ValueError(f"{name}: must be a path, got {path!r}")
    path = os.fspath(path)
    parent = os.path.dirname(os.path.abspath(path))
    above = parent
    while not os.path.exists(above):
        above = os.path.dirname(above)
    if not os.path.isdir(above):
        raise ValueError(f"{name}: {path!r} is not writable ({above} is a file, not a directory)")
    if os.path.isdir(path) and not (directory or path.endswith(".zarr")):
        raise ValueError(f"{name}: {path!r} is a directory")
    probe = os.path.join(parent, f".rsjax-probe-{uuid.uuid4().hex}")
    try:
        os.makedirs(parent, exist_ok=True)
        with open(probe, "w"):
            pass
        os.remove(probe)
    except OSError as e:
        raise ValueError(f"{name}: {path!r} is not writable ({e.strerror or e})") from None
    if os.path.exists(path) and not os.access(path, os.W_OK):
        raise ValueError(f"{name}: {path!r} is not writable (permission denied)")
    return path


def physical_memory() -> int | None:
    """Bytes of RAM on this machine (None where the OS does not say)."""
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def memory(name: str, nbytes: float, what: str) -> None:
    """Refuse, before anything is allocated, a run whose arrays would take more than half the RAM:
    it would fail with an out-of-memory error or swap for hours instead."""
    ram = physical_memory()
    if ram is not None and nbytes > ram / 2:
        raise ValueError(f"{name}: {what} would need about {nbytes / 2**30:.3g} GiB, more than half "
                         f"of this machine's {ram / 2**30:.3g} GiB")
