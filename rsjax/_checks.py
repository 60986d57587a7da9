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

from ._params import MIN_STEPS_PER_PERIOD, Params
from ._params import params as make_params

MAX_STEPS = 2**31 - 2  # the engine counts steps in int32


def real(name: str, value, copy: bool = True) -> np.ndarray:
    """``value`` as a float64 array of real numbers (not yet checked finite); with ``copy=False``
    the value itself where it is one already (a broadcast view stays a view)."""
    if np.ma.isMaskedArray(value):
        raise ValueError(f"{name}: masked arrays are not accepted (fill or compress them first)")
    if isinstance(value, (bool, np.bool_, str, bytes)):
        raise ValueError(f"{name}: must be a number, got {value!r}")
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: must be a number or an array of numbers, got {value!r}") from None
    if arr.dtype.kind not in "iuf":
        what = {
            "b": "booleans",
            "c": "complex numbers",
            "M": "datetimes",
            "m": "time deltas",
            "U": "strings",
            "S": "strings",
        }.get(arr.dtype.kind, f"dtype {arr.dtype}")
        if arr.dtype.kind == "O":
            what = "a ragged or mixed sequence" if arr.ndim else f"{type(value).__name__}"
        raise ValueError(f"{name}: must be real numbers, got {what}")
    return arr.astype(np.float64, copy=copy)


def distinct(arr: np.ndarray) -> np.ndarray:
    """The view of ``arr`` without its broadcast axes (stride 0): every distinct element once, so
    that checking a broadcast view allocates nothing of the size it stands for."""
    return arr[
        tuple(slice(0, 1) if st == 0 and n > 1 else slice(None) for st, n in zip(arr.strides, arr.shape))
    ]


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
        raise ValueError(
            f"{name}: must be a number in {'(' if lo_open else '['}{lo:g}, {hi:g}"
            f"{')' if hi_open else ']'}, got {value!r}"
        )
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
    # no copy: a broadcast view of a huge batch stays a view until its size has been checked
    # against the memory (simulate copies what it keeps, after that check)
    arr = real(name, x0, copy=False)
    want = {"batch": "(..., 5)", "list": "(5,) or (N, 5)", "one": "(5,)"}[kind]
    if (
        arr.ndim == 0
        or arr.shape[-1] != 5
        or (kind == "list" and arr.ndim > 2)
        or (kind == "one" and arr.ndim != 1)
    ):
        raise ValueError(f"{name}: must have shape {want}, got {arr.shape}")
    if arr.size == 0:
        raise ValueError(f"{name}: is empty")
    if not np.all(np.isfinite(distinct(arr))):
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


# a step below this is taken as the culprit of a step count the int32 counters cannot hold (the
# message names dt, not tf or T): no use of the regulator needs one, and float64 times of hundreds
# of seconds resolve little below it
TINY_DT = 1e-6
# tol is seconds of hitting time: below this float64 cannot tell two hitting times of hundreds of
# seconds apart, and the a-priori step it asks for overflows the step counts
MIN_TOL = 1e-15


def times(tf, dt, T, names=("tf", "dt", "T")) -> tuple[float, float]:
    """The horizon ``tf`` and step ``dt`` against the (array of) periods ``T``: dt small against the
    shortest T, and few enough steps per period and to tf for the engine's int32 step counters
    (named ``names``: the API's arguments, or a config's keys)."""
    n_tf, n_dt, n_T = names
    tf, dt = positive_scalar(n_tf, tf), positive_scalar(n_dt, dt)
    step_grid(tf, dt, positive(n_T, T), names)
    return tf, dt


def step_grid(tf: float, dt: float, T, names=("tf", "dt", "T")) -> None:
    """The relations times() checks, of values each already checked positive (a validated
    config's): dt small against the shortest T, few enough steps per period and to tf."""
    n_tf, n_dt, n_T = names
    t_min, t_max = float(np.min(T)), float(np.max(T))
    if dt > t_min / MIN_STEPS_PER_PERIOD:
        raise ValueError(
            f"{n_dt}: {dt:g} is not small against the period T={t_min:g}; "
            f"use dt <= T/{MIN_STEPS_PER_PERIOD} = {t_min / MIN_STEPS_PER_PERIOD:g}"
        )
    if t_max / dt > MAX_STEPS:  # the steps of one period, shared by the batch
        name = n_dt if dt < TINY_DT else n_T
        raise ValueError(
            f"{name}: the period T={t_max:g} s at a step of dt={dt:g} s is more than 2^31 "
            "steps per period (the engine counts them in int32)"
        )
    step_count(tf, dt, name=n_dt if dt < TINY_DT else n_tf)


def step_count(tf: float, h: float, name: str = "tf") -> None:
    """The engine counts steps in int32: tf / h must stay below 2^31."""
    if not tf / h <= MAX_STEPS:  # also NaN (an h that under- or overflowed)
        raise ValueError(f"{name}: {tf:g} s at a step of {h:g} s needs more than 2^31 steps")


def metric_grid(T, tf, dt) -> None:
    """A metric's fixed grid (rsjax.metric): T, tf and dt single positive numbers, and the steps of
    a period and of the horizon within the int32 counters."""
    T, tf, dt = positive_scalar("T", T), positive_scalar("tf", tf), positive_scalar("dt", dt)
    if T / dt > MAX_STEPS:
        raise ValueError(
            f"{'dt' if dt < TINY_DT else 'T'}: the period T={T:g} s at a step of dt={dt:g} s "
            "is more than 2^31 steps per period"
        )
    step_count(tf, min(dt, T / MIN_STEPS_PER_PERIOD), name="dt" if dt < TINY_DT else "tf")


def tolerance(name: str, tol) -> float:
    """tol, in seconds of hitting time: a finite number of at least MIN_TOL (the adaptive path's
    steps are its own, so no period or horizon bounds it)."""
    v = positive_scalar(name, tol)
    if v < MIN_TOL:
        raise ValueError(
            f"{name}: must be at least {MIN_TOL:g} s (float64 cannot resolve a hitting time finer), got {v:g}"
        )
    return v


def step(dt, tol, T=None, method: str = "rk4") -> float | None:
    """dt or tol, as simulate takes them: not both, and tol as tolerance() checks it; returns tol (a
    float, or None)."""
    if tol is None:
        return None
    if dt is not None:
        raise ValueError("dt: give dt or tol, not both")
    return tolerance("tol", tol)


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


def available_memory() -> int | None:
    """Bytes of RAM the kernel says it can hand out now without swapping (Linux's MemAvailable;
    None where the OS does not say)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def memory(name: str, nbytes: float, what: str) -> None:
    """Refuse, before anything is allocated, a run whose arrays would take more than half the RAM,
    or more than is available now (on a machine others share, half the RAM may not be free): it
    would fail with an out-of-memory error or swap for hours instead."""
    ram = physical_memory()
    if ram is not None and nbytes > ram / 2:
        raise ValueError(
            f"{name}: {what} would need about {nbytes / 2**30:.3g} GiB, more than half "
            f"of this machine's {ram / 2**30:.3g} GiB"
        )
    free = available_memory()
    if free is not None and nbytes > free:
        raise ValueError(
            f"{name}: {what} would need about {nbytes / 2**30:.3g} GiB, more than the "
            f"{free / 2**30:.3g} GiB this machine has available now"
        )


def simulation_memory(
    n: int,
    *,
    n_store: int,
    record_periods: int,
    call_lanes: int,
    call_store_slots: int,
    store_every: int = 0,
    tf: float | None = None,
) -> float:
    """Refuse (ValueError naming the option or argument that dominates, with the estimate) a
    simulate call of ``n`` trajectories that cannot fit half this machine's memory; returns the
    estimate in bytes. Per trajectory: the lane (about 64 numbers with its copies), the recorded
    norms and the stored states (5 numbers each), counted three times (the schedule's lanes, the
    engine's output, the result); and once, the buffers of one kernel call: ``call_lanes`` lanes,
    each with ``call_store_slots`` stored states (rsjax._engine: every call has the kernel's fixed
    size, whatever the batch). Nothing is allocated here, and all of it is integer arithmetic, so a
    request of any size is answered at once."""
    per_lane = {"initial_state": 64, "record_periods": int(record_periods), "store_every": 5 * int(n_store)}
    call = {"initial_state": 64 * int(call_lanes), "store_every": 5 * int(call_lanes) * int(call_store_slots)}
    parts = {k: 3 * v * int(n) + call.get(k, 0) for k, v in per_lane.items()}
    nbytes = 8.0 * sum(parts.values())
    name = max(parts, key=lambda k: parts[k])
    what = f"{n} trajectories with {record_periods} recorded periods and {n_store} stored states each"
    if name == "store_every" and tf is not None:  # what was typed: the option and the horizon
        what = f"{store_every} over tf={tf:g} s ({n_store} stored states of each of {n} trajectories)"
    memory(name, nbytes, what)
    return nbytes


def trajectory_count(name: str, n: int, record_periods: int = 32) -> None:
    """Before ``n`` initial conditions are sampled: refuse a count whose simulation cannot fit
    (its estimate as simulation_memory makes it, with the default Options), so that a huge
    ``--count`` is one line at once, not a MemoryError after the sampling."""
    n = integer(name, n)
    memory(name, 3.0 * 8 * (64 + record_periods) * n, f"{n} initial conditions")


def _existing(path: str) -> str:
    above = os.path.abspath(path)
    while not os.path.exists(above):
        above = os.path.dirname(above)
    return above


# a run does not fill a file system to its last byte: this part of it (at most DISK_RESERVE_MAX)
# stays free for the writers' own temporaries and the rest of the machine
DISK_RESERVE = 0.05
DISK_RESERVE_MAX = 10 * 2**30


def disk_space(writes) -> None:
    """Refuse, before any work, writes that cannot fit the free bytes of their file systems.
    ``writes``: (name, path, nbytes, what) for each; those on one file system are added up, and the
    refusal names the largest on the one short of room, with every estimate and the free bytes."""
    import shutil

    groups = {}
    for name, path, nbytes, what in writes:
        if not nbytes:
            continue
        where = _existing(path)
        try:
            dev = os.stat(where).st_dev
        except OSError:
            continue
        groups.setdefault(dev, (where, []))[1].append((name, path, nbytes, what))
    for where, items in groups.values():
        try:
            usage = shutil.disk_usage(where)
        except OSError:
            continue
        need = sum(i[2] for i in items)
        reserve = min(usage.total * DISK_RESERVE, DISK_RESERVE_MAX)
        if need + reserve > usage.free:
            name = max(items, key=lambda i: i[2])[0]
            detail = " and ".join(
                f"{what} {path!r} (about {_size(nbytes)})" for _n, path, nbytes, what in items
            )
            raise ValueError(
                f"{name}: {detail} need about {_size(need)} on the file system of {where}, "
                f"which has {_size(usage.free)} free (of which {_size(reserve)} is left to "
                "the rest of the machine); choose a place with more room, or a smaller sweep"
            )


def _size(n: float) -> str:
    for unit, size in (("TiB", 2**40), ("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= size:
            return f"{n / size:.3g} {unit}"
    return f"{int(n)} B"
