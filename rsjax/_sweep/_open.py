"""A sweep's chunk store as opened (StoreHandle, the base of rsjax._sweep._store.ChunkStore): its
attrs and lock, and how it is opened under that lock, created, validated and closed. The chunks
themselves, their reading, writing and checksums, are rsjax._sweep._store; the lock is
rsjax._sweep._lock.

Why so:
- A running sweep holds a lock beside the store (``PATH.lock``: an flock, with the holder's PID and
  host written in it for the message that refuses a second run), PATH the store's resolved real
  path (so every alias of the store takes the one lock), and an flock on the store directory itself
  (so a deleted lock file lets no second run resume or discard it); the holder checks its lock
  file is still its own before each commit, and stops if not. The store is created, discarded
  (``overwrite``) and written only under it, so two runs never share a store, and a temporary
  ``PATH.creating-*`` or ``PATH.discarded-*`` found while holding it was left by a dead process.
- The store is created under a temporary name and renamed into place, so a store at its path always
  has its metadata and attrs complete.
"""

from __future__ import annotations

import errno
import glob
import json
import os
import shutil
import uuid
from typing import Self

import numpy as np

from ._chunks import MARKER, VARIABLES, _first_line, _fsync
from ._lock import HOST, StoreLock, pid_alive, store_identity

# bump when the arrays or attrs below change meaning (3: checksums in the done-markers; 4: the
# checksums bind the store's id and the config key)
LAYOUT = 4


class StoreDamaged(OSError):
    """The store holds data that cannot be trusted and cannot be recomputed here; errno EIO, the
    message (``strerror``) names the chunk or the file."""

    def __init__(self, message: str):
        super().__init__(errno.EIO, message)


def _refuse_another(path: str, old: dict, config_hash: str) -> None:
    """An existing store that is not this sweep's, without --overwrite: another layout (another
    rsjax) or another config, said in one line."""
    if old.get("rsjax_sweep_store") != LAYOUT:
        raise ValueError(
            f"store: {path!r} was made by another version of rsjax (store layout "
            f"{old.get('rsjax_sweep_store')}, now {LAYOUT}: its chunks lack the checksums "
            f"that bind them to their store and config, or arrays this one writes); pass "
            f"--overwrite to discard it, or choose another --out"
        )
    raise ValueError(
        f"config: differs from the one that made the store {path!r} (config hash "
        f"{str(old.get('config_hash'))[:12]}, now {config_hash[:12]}); pass --overwrite "
        f"to discard it, or choose another --out"
    )


class StoreHandle:
    """A store as opened: with :meth:`open` (driver: takes the lock) or :meth:`attach` (a worker
    writing into a store that exists, under its driver's lock)."""

    def __init__(self, group, path: str | None, lock: StoreLock | None = None):
        self.group = group
        self.path = path  # None for an in-memory store (no fsync, no sharing)
        self.lock = lock
        a = group.attrs
        self.n_total = int(a["n_total"])
        self.chunk_size = int(a["chunk_size"])
        self.n_chunks = int(a["n_chunks"])
        self.config_hash = a["config_hash"]
        self.store_id = a.get("store_id")
        self.bad_markers = {}

    @property
    def binding(self) -> str:
        """What every checksum of this store binds besides a chunk's place: the store and config."""
        return f"store {self.store_id} config {self.config_hash}"

    def __repr__(self):
        return f"ChunkStore({self.path or 'in memory'!s}, {self.n_chunks} chunks of {self.chunk_size})"

    @property
    def where(self) -> str:
        return repr(self.path) if self.path else "the in-memory store"

    # ---- opening ---------------------------------------------------------------------------
    @classmethod
    def open(
        cls,
        path: str | None,
        *,
        config_hash: str,
        n_total: int,
        chunk_size: int,
        attrs: dict,
        overwrite: bool = False,
    ) -> Self:
        """The store at ``path`` if it holds this config (whatever its chunk size), else a new one,
        locked until :meth:`close`. A store of another config is refused unless ``overwrite``; a
        store another live sweep holds is refused (StoreBusy, naming it) even with ``overwrite``;
        ``path=None`` is in memory."""
        import zarr

        meta = dict(
            attrs,
            rsjax_sweep_store=LAYOUT,
            config_hash=config_hash,
            n_total=int(n_total),
            chunk_size=int(chunk_size),
            n_chunks=-(-int(n_total) // int(chunk_size)),
            store_id=uuid.uuid4().hex,
        )
        if path is None:
            from zarr.storage import MemoryStore

            group = zarr.open_group(MemoryStore(), mode="w")
            cls._create_arrays(group, meta)
            return cls(group, None)
        path = store_identity(path)  # the store, not the name it was given by
        lock = StoreLock(path).acquire(overwrite)
        try:
            cls._clean_stale(path)
            if os.path.lexists(path):
                # whatever its lock file says, a store another live process holds is not touched
                lock.hold_dir(path, overwrite)
                old = cls._read_attrs(path)
                if old is None:
                    if not cls._looks_like_store(path):
                        raise ValueError(
                            f"store: {path!r} exists and is not an rsjax sweep store; "
                            f"move it away or choose another --store"
                        )
                    if not overwrite:
                        raise StoreDamaged(
                            f"store: {path!r} is damaged: its metadata (zarr.json) cannot be read, so "
                            f"no chunk in it can be trusted; pass --overwrite to discard it and start again"
                        )
                elif (
                    old.get("config_hash") == config_hash
                    and old.get("rsjax_sweep_store") == LAYOUT
                    and not overwrite
                ):
                    store = cls(zarr.open_group(path, mode="r+"), path, lock)
                    store._validate()
                    return store
                elif not overwrite:
                    _refuse_another(path, old, config_hash)
                # renamed away first, so that a kill mid-delete leaves no half store at the path
                gone = f"{path}.discarded-{HOST}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
                os.rename(path, gone)
                shutil.rmtree(gone, ignore_errors=True)
                lock.release_dir()
            return cls._create(path, meta, lock)
        except BaseException:
            lock.release()
            raise

    @classmethod
    def _create(cls, path: str, meta: dict, lock) -> Self:
        """A new store at ``path``, made under a temporary name and renamed into place once its
        metadata is on disk, so that a kill leaves no half store at the path; ``lock`` goes with
        it."""
        import zarr

        tmp = f"{path}.creating-{HOST}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        try:
            group = zarr.open_group(tmp, mode="w")
            cls._create_arrays(group, meta)
            for root, _dirs, files in os.walk(tmp):  # the metadata on disk before the name exists
                for f in files:
                    _fsync(os.path.join(root, f))
                _fsync(root)
            lock.hold_dir(tmp)  # the directory's lock goes with it through the rename
            os.rename(tmp, path)
        except OSError as e:  # a full disk at the start: the path and the real cause
            shutil.rmtree(tmp, ignore_errors=True)
            raise OSError(e.errno, f"store: creating {path!r} failed ({e.strerror or e})") from e
        _fsync(os.path.dirname(os.path.abspath(path)))
        return cls(zarr.open_group(path, mode="r+"), path, lock)

    @classmethod
    def attach(cls, path: str, store_id: str | None = None) -> Self:
        """The store at ``path`` for writing chunks into (no lock: its driver holds it). With
        ``store_id``, refuse a store that is not the one the driver opened (it was discarded and
        made again since), so that a stray worker never writes into another run's store."""
        import zarr

        try:
            store = cls(zarr.open_group(path, mode="r+"), path)
        except (OSError, KeyError, ValueError) as e:
            raise OSError(errno.ENOENT, f"store: cannot open {path!r} ({_first_line(e)})") from e
        if store_id is not None and store.store_id != store_id:
            raise OSError(
                errno.ESTALE,
                f"store: {path!r} is no longer the store this sweep opened (it was discarded and made again)",
            )
        return store

    def close(self) -> None:
        """Release the lock (the store stays readable, e.g. by a lazily loaded Dataset)."""
        if self.lock is not None:
            self.lock.release()
            self.lock = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    @staticmethod
    def _clean_stale(path: str) -> None:
        """Only the lock holder creates or discards a store, and we hold the lock: these are left
        by killed processes."""
        for pattern in (".creating-*", ".discarded-*"):
            for stale in glob.glob(glob.escape(path) + pattern):
                # NAME.creating-HOST-PID-TAG: never one of a live process here, whatever the lock
                # file says (it may have been deleted under its holder)
                host, _, rest = stale[len(path) + len(pattern) - 1 :].rpartition("-")[0].rpartition("-")
                if host == HOST and rest.isdigit() and pid_alive(int(rest)):
                    continue
                shutil.rmtree(stale, ignore_errors=True)

    @staticmethod
    def _read_attrs(path: str) -> dict | None:
        meta = os.path.join(path, "zarr.json")
        try:
            with open(meta) as f:
                attrs = json.load(f).get("attributes", {})
        except (OSError, ValueError, AttributeError):
            return None
        return attrs if isinstance(attrs, dict) and "rsjax_sweep_store" in attrs else None

    @staticmethod
    def _looks_like_store(path: str) -> bool:
        return os.path.isdir(os.path.join(path, "done")) and os.path.isdir(os.path.join(path, "status"))

    def _validate(self) -> None:
        """Every array there with the shape, dtype and chunking this store needs; a damaged array
        metadata file cannot be healed chunk by chunk, so it stops the run here, naming it."""
        want: dict[str, tuple[tuple[int, ...], tuple[int, ...], str]] = {
            name: ((self.n_total,), (self.chunk_size,), dtype) for name, (dtype, _f) in VARIABLES.items()
        }
        want["done"] = ((self.n_chunks, MARKER), (1, MARKER), "uint8")
        for name, (shape, chunks, dtype) in want.items():
            try:
                a = self.group[name]
                ok = (a.shape, a.chunks, a.dtype) == (shape, chunks, np.dtype(dtype))
                why = "" if ok else f"shape {a.shape}, chunks {a.chunks}, dtype {a.dtype}"
            except Exception as e:  # zarr raises many kinds for a missing or garbled zarr.json
                ok, why = False, _first_line(e)
            if not ok:
                raise StoreDamaged(
                    f"store: {self.path!r} is damaged: its array {name!r} cannot be "
                    f"used ({why}); pass --overwrite to discard it and start again"
                )

    @staticmethod
    def _create_arrays(group, meta: dict) -> None:
        n, cs = meta["n_total"], meta["chunk_size"]
        for name, (dtype, fill) in VARIABLES.items():
            group.create_array(
                name, shape=(n,), chunks=(cs,), dtype=dtype, fill_value=fill, dimension_names=("trajectory",)
            )
        # uncompressed: a marker is its checksums, 224 bytes, nothing to gain
        group.create_array(
            "done",
            shape=(meta["n_chunks"], MARKER),
            chunks=(1, MARKER),
            dtype="uint8",
            fill_value=0,
            compressors=None,
            dimension_names=("chunk", "digest"),
        )
        group.attrs.update(meta)
