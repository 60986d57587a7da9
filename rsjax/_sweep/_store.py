"""The chunk store of a resumable sweep: a Zarr group of flat per-trajectory arrays, one Zarr chunk
per sweep chunk, and one done-marker per sweep chunk.

Why this layout:
- One sweep chunk owns exactly one Zarr chunk of every array, so two chunks (two Dask workers) never
  write the same file, and redoing a chunk overwrites its files whole, never read-modify-write.
- A chunk is done only once its marker exists, and the marker is written after the data are on disk
  (fsync'd), so a SIGKILL or a power cut at any moment leaves at worst an unmarked chunk, which a
  rerun redoes. Zarr writes each file to a temporary name and renames it, so no file is ever torn.
- The store is created under a temporary name and renamed into place, so a store at its path always
  has its metadata and attrs complete.
- The flat index runs over (k_u, k_v, M, T, ic) in C order, so the finished arrays reshape to the
  landscape's dims without copying.
"""

from __future__ import annotations

import glob
import json
import os
import shutil
import uuid

import numpy as np

from .._status import Status

CONVERGED = int(Status.CONVERGED)

LAYOUT = 2   # bump when the arrays or attrs below change meaning (2: near_miss and the margins)
# per-trajectory arrays: dtype and the fill of a chunk never written (status 0: not computed)
VARIABLES = {"hitting_time": ("float64", np.nan), "status": ("int8", int(Status.RUNNING)),
             "peak_control": ("float64", np.nan), "effort": ("float64", np.nan),
             "near_miss": ("bool", False), "entry_margin": ("float64", np.nan),
             "prior_margin": ("float64", np.nan)}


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
        pass   # some file systems refuse fsync on directories; the data are written regardless
    finally:
        os.close(fd)


class ChunkStore:
    """Open with :meth:`open` (driver) or :meth:`attach` (a worker writing into a store that exists)."""

    def __init__(self, group, path: str | None):
        self.group = group
        self.path = path          # None for an in-memory store (no fsync, no sharing)
        a = group.attrs
        self.n_total = int(a["n_total"])
        self.chunk_size = int(a["chunk_size"])
        self.n_chunks = int(a["n_chunks"])
        self.config_hash = a["config_hash"]

    # ---- opening ---------------------------------------------------------------------------
    @classmethod
    def open(cls, path: str | None, *, config_hash: str, n_total: int, chunk_size: int, attrs: dict,
             overwrite: bool = False) -> ChunkStore:
        """The store at ``path`` if it holds this config (whatever its chunk size), else a new one.
        A store of another config is refused unless ``overwrite``; ``path=None`` is in memory."""
        import zarr

        meta = dict(attrs, rsjax_sweep_store=LAYOUT, config_hash=config_hash, n_total=int(n_total),
                    chunk_size=int(chunk_size), n_chunks=-(-int(n_total) // int(chunk_size)))
        if path is None:
            group = zarr.open_group(zarr.storage.MemoryStore(), mode="w")
            cls._create_arrays(group, meta)
            return cls(group, None)
        for stale in glob.glob(glob.escape(path) + ".creating-*"):   # left by a killed creation
            shutil.rmtree(stale, ignore_errors=True)
        if os.path.lexists(path):
            old = cls._read_attrs(path)
            if old is None:
                raise ValueError(f"store: {path!r} exists and is not an rsjax sweep store; move it away "
                                 f"or choose another --store")
            if old.get("config_hash") == config_hash and old.get("rsjax_sweep_store") == LAYOUT \
                    and not overwrite:
                return cls(zarr.open_group(path, mode="r+"), path)
            if not overwrite and old.get("rsjax_sweep_store") != LAYOUT:
                raise ValueError(
                    f"store: {path!r} was made by another version of rsjax (store layout "
                    f"{old.get('rsjax_sweep_store')}, now {LAYOUT}: it lacks arrays this one writes); "
                    f"pass --overwrite to discard it, or choose another --out")
            if not overwrite:
                raise ValueError(
                    f"config: differs from the one that made the store {path!r} (config hash "
                    f"{str(old.get('config_hash'))[:12]}, now {config_hash[:12]}); pass --overwrite to "
                    f"discard it, or choose another --out")
            shutil.rmtree(path)
        tmp = f"{path}.creating-{uuid.uuid4().hex[:8]}"
        group = zarr.open_group(tmp, mode="w")
        cls._create_arrays(group, meta)
        for root, _dirs, files in os.walk(tmp):     # the metadata on disk before the name exists
            for f in files:
                _fsync(os.path.join(root, f))
            _fsync(root)
        os.rename(tmp, path)
        _fsync(os.path.dirname(os.path.abspath(path)))
        return cls(zarr.open_group(path, mode="r+"), path)

    @classmethod
    def attach(cls, path: str) -> ChunkStore:
        import zarr

        return cls(zarr.open_group(path, mode="r+"), path)

    @staticmethod
    def _read_attrs(path: str) -> dict | None:
        meta = os.path.join(path, "zarr.json")
        try:
            with open(meta) as f:
                attrs = json.load(f).get("attributes", {})
        except (OSError, ValueError):
            return None
        return attrs if "rsjax_sweep_store" in attrs else None

    @staticmethod
    def _create_arrays(group, meta: dict) -> None:
        n, cs = meta["n_total"], meta["chunk_size"]
        for name, (dtype, fill) in VARIABLES.items():
            # write_empty_chunks: a chunk of all-NaN hitting times is still a file, so every done
            # chunk has all its files, and redoing one always replaces them
            group.create_array(name, shape=(n,), chunks=(cs,), dtype=dtype, fill_value=fill,
                               dimension_names=("trajectory",), config={"write_empty_chunks": True})
        group.create_array("done", shape=(meta["n_chunks"],), chunks=(1,), dtype="uint8",
                           fill_value=0, dimension_names=("chunk",), config={"write_empty_chunks": True})
        group.attrs.update(meta)

    # ---- chunks ----------------------------------------------------------------------------
    def bounds(self, i: int) -> tuple[int, int]:
        return chunk_bounds(i, self.chunk_size, self.n_total)

    def done(self) -> np.ndarray:
        """Boolean (n_chunks,): which chunks are complete."""
        return np.asarray(self.group["done"][:]) == 1

    def write_chunk(self, i: int, data: dict, names=None) -> None:
        """Write chunk ``i``'s region of every array (or of ``names``) and make it durable. A failed
        trajectory never carries a number: its hitting time is stored as NaN whatever it was."""
        lo, hi = self.bounds(i)
        status = np.asarray(data["status"]).astype(np.int8)
        if status.shape != (hi - lo,):
            raise ValueError(f"chunk {i}: expected {hi - lo} trajectories, got {status.shape}")
        values = dict(data, status=status,
                      hitting_time=np.where(status == CONVERGED, data["hitting_time"], np.nan))
        for name in names or VARIABLES:
            self.group[name][lo:hi] = np.asarray(values[name], dtype=VARIABLES[name][0])
        for name in names or VARIABLES:
            self._sync(name, i)

    def mark_done(self, i: int) -> None:
        """The marker, written last: only now does chunk ``i`` count as done."""
        self.group["done"][i] = 1
        self._sync("done", i)

    def _sync(self, name: str, i: int) -> None:
        if self.path is None:
            return
        key = self.group[name].metadata.encode_chunk_key((i,))
        f = os.path.join(self.path, name, *key.split("/"))
        _fsync(f)
        _fsync(os.path.dirname(f))   # the rename that put the file there

    def read(self) -> dict:
        """Every per-trajectory array, whole (call once every chunk is done)."""
        return {name: np.asarray(self.group[name][:]) for name in VARIABLES}
