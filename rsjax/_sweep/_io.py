"""Writing a landscape atomically (netCDF or Zarr, under a temporary name renamed into place) and
opening one back."""

from __future__ import annotations

import os
import shutil
import warnings


def _clean_stale_writes(parent: str, base: str) -> None:
    """Remove ``.BASE.writing-HOST-PID`` (and ``.writing-PID``, from older versions) left in
    ``parent`` by a write whose process is dead: only ours, on this host, can be told dead."""
    from ._store import HOST, pid_alive

    prefix = f".{base}.writing-"
    try:
        names = os.listdir(parent)
    except OSError:
        return
    for name in names:
        if not name.startswith(prefix):
            continue
        tag = name[len(prefix) :]
        tag = tag[: -len(".old")] if tag.endswith(".old") else tag
        host, _, pid = tag.rpartition("-")
        if not pid.isdigit() or (host and host != HOST) or pid_alive(int(pid)):
            continue
        stale = os.path.join(parent, name)
        if os.path.isdir(stale) and not os.path.islink(stale):
            shutil.rmtree(stale, ignore_errors=True)
        else:
            try:
                os.remove(stale)
            except OSError:
                pass


def write(ds, path: str) -> str:
    """Write ``ds`` to ``path`` (.zarr or netCDF) under a temporary name, then rename it into place:
    a kill mid-write never leaves a torn file where the output should be, and what such a kill
    left is removed by the next write. Dask-backed variables (a large sweep's per-trajectory
    arrays) are computed block by block as they are written, on threads of this process."""
    from ._store import HOST

    parent = os.path.dirname(os.path.abspath(path))
    os.makedirs(parent, exist_ok=True)
    _clean_stale_writes(parent, os.path.basename(path))
    tmp = os.path.join(parent, f".{os.path.basename(path)}.writing-{HOST}-{os.getpid()}")
    try:
        with _local_scheduler():
            if path.endswith(".zarr"):
                with warnings.catch_warnings():
                    # zarr 3 warns that string coords ("state") and consolidated metadata are not in
                    # the v3 spec yet; xarray reads both back
                    warnings.filterwarnings("ignore", message=".*Zarr V3 specification")
                    warnings.filterwarnings("ignore", message="Consolidated metadata")
                    ds.to_zarr(tmp, mode="w")
            else:
                ds.to_netcdf(tmp)
        if path.endswith(".zarr") and os.path.isdir(path):
            old = tmp + ".old"
            os.rename(path, old)
            os.rename(tmp, path)
            shutil.rmtree(old)
        else:
            os.replace(tmp, path)
    finally:
        if os.path.isdir(tmp):
            shutil.rmtree(tmp, ignore_errors=True)
        elif os.path.exists(tmp):
            os.remove(tmp)
    return path


class _local_scheduler:
    """Dask arrays of the store are read here, never shipped to a distributed Client the caller
    may have made the default: its workers need not see the store, an in-memory one least."""

    def __enter__(self):
        try:
            import dask.config
        except ImportError:
            self._cm = None
            return self
        self._cm = dask.config.set(scheduler="threads")
        self._cm.__enter__()
        return self

    def __exit__(self, *exc):
        if self._cm is not None:
            self._cm.__exit__(*exc)


def open_dataset(path, name: str = "landscape"):
    """A sweep output (.nc or .zarr) opened with xarray, or ValueError naming ``name``."""
    import xarray as xr

    if not isinstance(path, str) or not path.endswith((".nc", ".zarr")):
        raise ValueError(f"{name}: must be a .nc or .zarr sweep output, got {path!r}")
    try:
        ds = xr.open_zarr(path) if path.endswith(".zarr") else xr.open_dataset(path)
    except (OSError, ValueError, KeyError) as e:
        raise ValueError(f"{name}: cannot read {path!r} ({e})") from None
    if "hitting_time_max" not in ds:
        raise ValueError(f"{name}: {path!r} is not an rsjax sweep output")
    return ds
