"""The lock a running sweep holds on its store: an flock on ``PATH.lock`` beside it (released by the
kernel when the process dies, so never stale), or an exclusive-create file where the file system has
no flock (taken over from a dead holder on this host). The file names its holder.

A store is one store whatever it is called: ``PATH`` is the store's resolved real path (symlinks,
``..``, a trailing slash and a relative name all resolve to it), so every alias takes the one lock.
And the holder also holds an flock on the store directory itself, on a descriptor of it: that lock
is on the directory's inode, so no name, no deleted lock file and no rename can get around it (as
SQLite locks the database file, not its name). A second run that finds the store directory locked
is refused (it never resumes it and never discards it); a holder whose lock file vanished notices
it before its next commit (``verify``) and stops."""

from __future__ import annotations

import errno
import json
import os
import socket
import time
import uuid


class StoreBusy(ValueError):
    """The store is locked by another live sweep (its PID and host are in the message)."""


class LockLost(OSError):
    """The lock file of the store this run holds was removed, or replaced, while it was held: a
    second run may take it now, so this one stops before its next commit (errno ENOLCK)."""

    def __init__(self, message: str):
        super().__init__(errno.ENOLCK, message)


def store_identity(path) -> str:
    """The path a store is locked and known by: its resolved real path, so that a symlink to it,
    a trailing slash, ``..`` or a relative name is the same store."""
    return os.path.realpath(os.fspath(path))


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` exists on this host (a zombie counts: it has not been reaped)."""
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # someone else's process
    except (OverflowError, ValueError):
        return False
    return True


HOST = socket.gethostname()
# where flock is not there (Lustre mounted without -o flock, some FUSE file systems) the lock is an
# O_EXCL file, stale when its holder is a dead process on this host
_NO_FLOCK = {errno.ENOLCK, errno.ENOSYS, errno.EOPNOTSUPP, errno.EINVAL}
STALE_EMPTY_LOCK_S = 30.0  # a holder writes its name at once; an empty lock file this old has none


class StoreLock:
    """``PATH.lock`` beside the store (beside, not inside: the store directory itself is replaced
    when it is created or discarded). Held for the whole run; released by ``release`` or by the
    kernel when the process dies, so a lock is never stale. The file names its holder (PID, host,
    start time) for the message that refuses a second run; it is removed on release."""

    def __init__(self, store_path: str):
        self.store = store_identity(store_path)
        self.path = self.store + ".lock"
        self._fd = None
        self._dir_fd = None  # the flock on the store directory itself (hold_dir)
        self._exclusive = False  # the O_EXCL fallback (no flock on this file system)
        self._token = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def holder(self) -> dict | None:
        try:
            with open(self.path) as f:
                info = json.load(f)
        except (OSError, ValueError):
            return None
        return info if isinstance(info, dict) else None

    def _info(self) -> bytes:
        self._token = uuid.uuid4().hex
        return json.dumps(
            {
                "pid": os.getpid(),
                "host": HOST,
                "since": time.strftime("%Y-%m-%d %H:%M:%S"),
                "token": self._token,
            }
        ).encode()

    def verify(self) -> None:
        """LockLost unless the lock file at its path is still the one this run holds: a lock file
        deleted (or replaced) while held no longer keeps a second run out, so the holder stops
        before it commits anything more."""
        if self._fd is None:
            return
        try:
            if self._exclusive:
                same = (self.holder() or {}).get("token") == self._token
            else:
                same = os.path.samestat(os.fstat(self._fd), os.stat(self.path))
        except OSError:
            same = False
        if not same:
            # no "store: " in front: the executor names the chunk and what is kept around it
            raise LockLost(
                f"the lock file {self.path} was removed or replaced under this sweep "
                "(another sweep could take the store now): stopped"
            )

    def hold_dir(self, directory: str | None = None, overwrite: bool = False) -> None:
        """An flock on the store directory (``directory``, default the store), on a descriptor of
        it: held while this run uses the store, and taken before a store found at the path is
        resumed or discarded, so that a store another live process holds is never touched, whatever
        happened to the lock file. Where the file system has no flock this adds nothing."""
        import fcntl

        self.release_dir()
        try:
            fd = os.open(directory or self.store, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
        except OSError:
            return  # not a directory: whoever opens it says what it is
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            why = (
                "--overwrite cannot discard a store that another sweep is writing"
                if overwrite
                else "two sweeps cannot share a store"
            )
            raise StoreBusy(
                f"store: {self.store!r} is in use by another live process (it holds a lock "
                f"on the store directory itself, whatever its lock file {self.path} says); "
                f"{why}: wait for it to finish, or choose another --store"
            ) from None
        except OSError as e:
            os.close(fd)
            # NFS emulates flock with fcntl locks, which refuse an exclusive lock on a read-only
            # descriptor (EBADF): the lock file alone guards such a store, as before
            if e.errno not in _NO_FLOCK | {errno.EBADF}:
                raise
            return
        self._dir_fd = fd

    def release_dir(self) -> None:
        if self._dir_fd is not None:
            fd, self._dir_fd = self._dir_fd, None
            os.close(fd)

    def busy(self, overwrite: bool) -> StoreBusy:
        info = self.holder()
        who = (
            f"PID {info.get('pid')} on {info.get('host')}, since {info.get('since')}"
            if info
            else f"a process that holds {self.path}"
        )
        why = (
            "--overwrite cannot discard a store that another sweep is writing"
            if overwrite
            else "two sweeps cannot share a store"
        )
        return StoreBusy(
            f"store: {self.store!r} is in use by another sweep ({who}); {why}: wait "
            "for it to finish, or choose another --store"
        )

    def acquire(self, overwrite: bool = False) -> StoreLock:
        """Take the lock (StoreBusy where a live process holds it); an OSError here (a full disk
        as the holder's name is written, a read-only directory) names the lock file and its cause."""
        try:
            return self._acquire(overwrite)
        except OSError as e:
            if self._fd is not None:
                self.release()
            if isinstance(e, LockLost) or str(e).startswith("store: "):
                raise
            raise OSError(e.errno, f"store: cannot lock {self.path} ({e.strerror or e})") from e

    def _acquire(self, overwrite: bool = False) -> StoreLock:
        import fcntl

        os.makedirs(os.path.dirname(os.path.abspath(self.path)), exist_ok=True)
        for _ in range(100):
            try:
                fd, created = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644), True
            except FileExistsError:
                try:
                    fd, created = os.open(self.path, os.O_RDWR), False
                except FileNotFoundError:  # its holder released it just now
                    continue
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                raise self.busy(overwrite) from None
            except OSError as e:
                if e.errno not in _NO_FLOCK:
                    os.close(fd)
                    raise
                if created:  # made with O_EXCL: it is ours, as the fallback would make it
                    os.write(fd, self._info())
                    self._fd, self._exclusive = fd, True
                    return self
                os.close(fd)
                return self._acquire_exclusive(overwrite)
            # the holder before us removes the file as it releases it: a lock on a file no longer
            # at the path locks nothing, so open the path again
            try:
                same = os.path.samestat(os.fstat(fd), os.stat(self.path))
            except FileNotFoundError:
                same = False
            if not same:
                os.close(fd)
                continue
            self._fd = fd  # held: from here release() removes the file, also if this fails
            os.ftruncate(fd, 0)
            os.write(fd, self._info())
            return self
        raise OSError(errno.EAGAIN, f"store: could not lock {self.path}")

    def _acquire_exclusive(self, overwrite: bool) -> StoreLock:
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644)
            except FileExistsError:
                info = self.holder()
                if info is None:  # not yet written, or its writer died before writing it
                    try:
                        stale = time.time() - os.path.getmtime(self.path) > STALE_EMPTY_LOCK_S
                    except FileNotFoundError:
                        continue
                else:
                    stale = info.get("host") == HOST and not pid_alive(info.get("pid", -1))
                if not stale:
                    raise self.busy(overwrite) from None
                try:
                    os.remove(self.path)
                except FileNotFoundError:
                    pass
                continue
            os.write(fd, self._info())
            self._fd, self._exclusive = fd, True
            return self
        raise self.busy(overwrite)

    def release(self) -> None:
        self.release_dir()
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        try:
            if self._exclusive:
                info = self.holder()
                if info is None or info.get("pid") == os.getpid():
                    os.remove(self.path)
            elif os.path.samestat(os.fstat(fd), os.stat(self.path)):
                os.remove(self.path)  # while still holding it: see acquire (never another's)
        except FileNotFoundError:
            pass
        finally:
            os.close(fd)  # closing drops the flock
