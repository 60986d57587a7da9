"""The chunk layout of a sweep store: which trajectories a chunk holds, where the store of an output
lies, the checksum of a chunk's array, and the canonical form of what a chunk writes."""

from __future__ import annotations

import hashlib
import os

import numpy as np

from .._status import Status

CONVERGED = int(Status.CONVERGED)
# per-trajectory arrays: dtype and the fill of a chunk never written (status 0: not computed)
VARIABLES = {
    "hitting_time": ("float64", np.nan),
    "status": ("int8", int(Status.RUNNING)),
    "peak_control": ("float64", np.nan),
    "effort": ("float64", np.nan),
    "near_miss": ("bool", False),
    "entry_margin": ("float64", np.nan),
    "prior_margin": ("float64", np.nan),
}
DIGEST = 32  # bytes of one SHA-256
MARKER = DIGEST * len(VARIABLES)  # a done-marker: one digest per array, in VARIABLES order
# chunks read at once when checking or assembling: large reads are fast, and this many trajectories
# (42 bytes each) is a small part of any machine's memory
READ_TRAJECTORIES = 1 << 20
MARKER_RUN = 1 << 16  # done-markers read at once (224 bytes each)


def chunk_bounds(i: int, chunk_size: int, n_total: int) -> tuple[int, int]:
    """The flat trajectories lo..hi of chunk ``i``."""
    lo = i * chunk_size
    return lo, min(lo + chunk_size, n_total)


def default_store_path(output: str) -> str:
    """The chunk store beside an output: ``out/sweep.nc`` -> ``out/sweep.chunks.zarr``."""
    return os.path.splitext(output)[0] + ".chunks.zarr"


def _fsync(path: str) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except FileNotFoundError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass  # some file systems refuse fsync on directories; the data are written regardless
    finally:
        os.close(fd)


def _first_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0]}" if text else type(e).__name__


# ------------------------------------------------------------------------------------ the store


def digest(name: str, i: int, lo: int, hi: int, values, binding: str) -> bytes:
    """The checksum of array ``name``'s values in chunk ``i`` (trajectories lo..hi) of the store
    and config that ``binding`` names (ChunkStore.binding: the store's id and the config key): the
    index, bounds and binding are part of it, so a chunk file moved to another chunk, or copied
    with its marker from another store or another config, does not check out."""
    h = hashlib.sha256(f"rsjax-chunk {name} {i} {lo} {hi} {binding}\n".encode())
    h.update(np.ascontiguousarray(values, dtype=np.dtype(VARIABLES[name][0]).newbyteorder("<")).tobytes())
    return h.digest()


def _canonical(values: dict, n: int) -> dict:
    """The values as stored: each array's dtype; a failed trajectory's hitting time NaN whatever it
    was; every NaN the one NaN (its sign and payload are not data, and the fill value's is this)."""
    status = np.asarray(values["status"]).astype(np.int8)
    if status.shape != (n,):
        raise ValueError(f"expected {n} trajectories, got {status.shape}")
    out = dict(
        values, status=status, hitting_time=np.where(status == CONVERGED, values["hitting_time"], np.nan)
    )
    for name, (dtype, _fill) in VARIABLES.items():
        v = np.asarray(out[name], dtype=dtype)
        if v.shape != (n,):
            raise ValueError(f"{name}: expected {n} values, got {v.shape}")
        out[name] = np.where(np.isnan(v), np.nan, v) if v.dtype.kind == "f" else v
    return out
