"""The chunk store of a resumable sweep: a Zarr group of flat per-trajectory arrays, one Zarr chunk
per sweep chunk, and one done-marker per sweep chunk that holds the checksums of its data.

Why this layout:
- One sweep chunk owns exactly one Zarr chunk of every array, so two chunks (two Dask workers) never
  write the same file, and redoing a chunk overwrites its files whole, never read-modify-write.
- A chunk is done only once its marker exists, and the marker is written after the data are on disk
  (fsync'd), so a SIGKILL or a power cut at any moment leaves at worst an unmarked chunk, which a
  rerun redoes. Zarr writes each file to a temporary name and renames it, so no file is ever torn.
- The marker is the SHA-256 of each array's values in the chunk, with the chunk's index and bounds,
  the config key and the store's own id (a random id written when the store is made), one file
  written at once, so "done" and "what done means" cannot disagree, and a chunk and its marker
  copied from another store, or another config's, or moved to another chunk, do not check out and
  are recomputed, naming the chunk. A chunk is only ever read through these checksums (``check``,
  ``read``): a deleted, truncated, swapped or bit-flipped file reads as damage naming the chunk,
  never as numbers. The checksums are of the decoded values, so they hold whatever the codec, and a
  chunk Zarr left unwritten because it is all fill value checks out as the fill value it is.
- A running sweep holds a lock beside the store (``PATH.lock``: an flock, with the holder's PID and
  host written in it for the message that refuses a second run), PATH the store's resolved real
  path (so every alias of the store takes the one lock), and an flock on the store directory itself
  (so a deleted lock file lets no second run resume or discard it); the holder checks its lock
  file is still its own before each commit, and stops if not. The store is created, discarded
  (``overwrite``) and written only under it, so two runs never share a store, and a temporary
  ``PATH.creating-*`` or ``PATH.discarded-*`` found while holding it was left by a dead process.
- The store is created under a temporary name and renamed into place, so a store at its path always
  has its metadata and attrs complete.
- The flat index runs over (k_u, k_v, M, T, ic) in C order, so the finished arrays reshape to the
  landscape's dims without copying.
"""

from __future__ import annotations

import errno
import glob
import json
import os
import shutil
import uuid

import numpy as np

from ._chunks import (
    DIGEST,
    MARKER,
    MARKER_RUN,
    READ_TRAJECTORIES,
    VARIABLES,
    _canonical,
    _first_line,
    _fsync,
    chunk_bounds,
    default_store_path,  # noqa: F401  (re-exported: the store's API)
    digest,
)
from ._lock import HOST, LockLost, StoreBusy, StoreLock, pid_alive, store_identity  # noqa: F401  (re-exported)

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


class ChunkStore:
    """Open with :meth:`open` (driver: takes the lock) or :meth:`attach` (a worker writing into a
    store that exists, under its driver's lock)."""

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
    ) -> ChunkStore:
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
            group = zarr.open_group(zarr.storage.MemoryStore(), mode="w")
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
    def _create(cls, path: str, meta: dict, lock) -> ChunkStore:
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
    def attach(cls, path: str, store_id: str | None = None) -> ChunkStore:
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
        want = {name: ((self.n_total,), (self.chunk_size,), dtype) for name, (dtype, _f) in VARIABLES.items()}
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

    # ---- chunks ----------------------------------------------------------------------------
    def bounds(self, i: int) -> tuple[int, int]:
        return chunk_bounds(i, self.chunk_size, self.n_total)

    def _markers(self, c0: int = 0, c1: int | None = None) -> np.ndarray:
        """The markers of chunks c0..c1, (n, MARKER) uint8; an unreadable one reads as none, and
        is noted in ``bad_markers`` ({chunk: why}) for the run to name it."""
        c1 = self.n_chunks if c1 is None else c1
        arr = self.group["done"]
        try:
            return np.asarray(arr[c0:c1])
        except Exception:  # one damaged marker file: read them one by one
            out = np.zeros((c1 - c0, MARKER), np.uint8)
            for k in range(c0, c1):
                try:
                    out[k - c0] = arr[k]
                except Exception as e:
                    self.bad_markers[k] = f"its done-marker is unreadable ({_first_line(e)})"
            return out

    def done(self) -> np.ndarray:
        """Boolean (n_chunks,): which chunks are marked done (not yet whether they check out); an
        unreadable marker counts as not done (and is in ``bad_markers``)."""
        self.bad_markers = {}
        out = np.zeros(self.n_chunks, bool)
        per = MARKER_RUN  # in runs: the markers themselves are 224 bytes a chunk
        for c0 in range(0, self.n_chunks, per):
            c1 = min(self.n_chunks, c0 + per)
            out[c0:c1] = self._markers(c0, c1).any(axis=1)
        return out

    def write_chunk(self, i: int, data: dict, names=None) -> bytes:
        """Write chunk ``i``'s region of every array (or of ``names``) and make it durable; returns
        its marker (the checksums of what was written), for :meth:`mark_done`."""
        if self.lock is not None:
            self.lock.verify()  # a store deleted or taken over under this run: one line, now
        lo, hi = self.bounds(i)
        try:
            values = _canonical(data, hi - lo)
        except ValueError as e:
            raise ValueError(f"chunk {i}: {e}") from None
        for name in names or VARIABLES:
            self.group[name][lo:hi] = values[name]
        for name in names or VARIABLES:
            self._sync(name, (i,))
        return b"".join(digest(name, i, lo, hi, values[name], self.binding) for name in VARIABLES)

    def mark_done(self, i: int, marker: bytes) -> None:
        """The marker, written last: only now does chunk ``i`` count as done."""
        if not isinstance(marker, (bytes, bytearray)) or len(marker) != MARKER:
            raise ValueError(f"chunk {i}: a done-marker is {MARKER} bytes of checksums")
        if self.lock is not None:
            self.lock.verify()  # a commit only while the lock file is still ours
        self.group["done"][i] = np.frombuffer(bytes(marker), np.uint8)
        self._sync("done", (i, 0))

    def unmark(self, i: int) -> None:
        """Chunk ``i`` is pending again (it failed its checks; it is recomputed)."""
        self.group["done"][i] = 0
        self._sync("done", (i, 0))

    def _sync(self, name: str, coords: tuple) -> None:
        if self.path is None:
            return
        key = self.group[name].metadata.encode_chunk_key(coords)
        f = os.path.join(self.path, name, *key.split("/"))
        _fsync(f)
        _fsync(os.path.dirname(f))  # the rename that put the file there

    def _runs(self, chunks):
        """Consecutive chunk indices in runs read at once (at most READ_TRAJECTORIES each)."""
        per = max(1, READ_TRAJECTORIES // self.chunk_size)
        run = []
        for i in sorted(chunks):
            if run and (i != run[-1] + 1 or len(run) >= per):
                yield run
                run = []
            run.append(i)
        if run:
            yield run

    def _read_run(self, run, names, markers):
        """Chunks ``run`` (consecutive) of ``names``: ({name: values of the run}, {chunk: why it
        is damaged}). A run that does not read whole is read chunk by chunk to name the culprit."""
        lo, hi = self.bounds(run[0])[0], self.bounds(run[-1])[1]
        damaged = {}
        for i in run:
            if not markers[i - run[0]].any():
                damaged[i] = "not marked done"
        values = {}
        for k, name in enumerate(VARIABLES):
            if name not in names:
                continue
            arr = self.group[name]
            try:
                block = np.asarray(arr[lo:hi])
            except Exception:
                block = np.empty(hi - lo, VARIABLES[name][0])
                for i in run:
                    a, b = self.bounds(i)
                    try:
                        block[a - lo : b - lo] = arr[a:b]
                    except Exception as e:
                        damaged.setdefault(i, f"{name} unreadable ({_first_line(e)})")
            for i in run:
                if i in damaged:
                    continue
                a, b = self.bounds(i)
                want = markers[i - run[0]][k * DIGEST : (k + 1) * DIGEST].tobytes()
                if digest(name, i, a, b, block[a - lo : b - lo], self.binding) != want:
                    damaged[i] = (
                        f"{name} does not match the checksum in its done-marker (damaged, "
                        "or copied from another store or config)"
                    )
            values[name] = block
        return values, damaged

    def check(self, chunks=None, names=None) -> dict:
        """{chunk: why} for each of ``chunks`` (default all) that is not marked done or whose data
        do not match its checksums (deleted, truncated, swapped, flipped, unreadable files)."""
        chunks = range(self.n_chunks) if chunks is None else chunks
        names = tuple(names or VARIABLES)
        damaged = {}
        for run in self._runs(chunks):
            markers = self._markers(run[0], run[-1] + 1)
            damaged.update(self._read_run(run, names, markers)[1])
        return damaged

    def damage_message(self, i: int, why: str) -> str:
        lo, hi = self.bounds(i)
        return f"chunk {i} (trajectories {lo}..{hi - 1}) of {self.where}: {why}"

    def read(self, lo: int = 0, hi: int | None = None, names=None) -> dict:
        """Trajectories lo..hi of every array (or of ``names``), each chunk checked against its
        checksums; StoreDamaged naming the first chunk that is not done or does not check out."""
        hi = self.n_total if hi is None else hi
        names = tuple(names or VARIABLES)
        c0, c1 = lo // self.chunk_size, -(-hi // self.chunk_size)
        out = {name: np.empty(hi - lo, VARIABLES[name][0]) for name in names}
        for run in self._runs(range(c0, c1)):
            markers = self._markers(run[0], run[-1] + 1)
            values, damaged = self._read_run(run, names, markers)
            if damaged:
                i = min(damaged)
                raise StoreDamaged(
                    f"store: {self.damage_message(i, damaged[i])}; a rerun of the same command recomputes it"
                )
            a, b = self.bounds(run[0])[0], self.bounds(run[-1])[1]
            s, e = max(a, lo), min(b, hi)
            for name in names:
                out[name][s - lo : e - lo] = values[name][s - a : e - a]
        return out
