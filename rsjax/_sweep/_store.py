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
- The store is opened, created and discarded under a lock, and created under a temporary name
  (rsjax._sweep._open, the store as opened, says why).
- The flat index runs over (k_u, k_v, M, T, ic) in C order, so the finished arrays reshape to the
  landscape's dims without copying.
"""

from __future__ import annotations

import os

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
from ._open import LAYOUT, StoreDamaged, StoreHandle  # noqa: F401  (re-exported)


class ChunkStore(StoreHandle):
    """A sweep's chunk store: its chunks written, marked done, checked and read through their
    checksums. Open with :meth:`open` (driver: takes the lock) or :meth:`attach` (a worker writing
    into a store that exists, under its driver's lock); see rsjax._sweep._open."""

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
