"""The fault tests' worker-killing hook, kept out of rsjax: a Dask worker preload.

``armed(flag)`` (a context manager, around the making of a cluster) puts this file in Dask's
``distributed.worker.preload`` and names ``flag`` in KILL_HOOK_ENV, both of which the workers
spawned then inherit. In each such worker, dask_setup wraps ChunkStore.write_chunk: while the
file ``flag`` exists, the first task to claim it (by deleting it) writes half a chunk of garbage
(hitting_time zeroed) in place of its chunk, records its pid in ``flag.killed`` and kills its own
worker process with SIGKILL, before the chunk is marked done. Everything else runs as shipped.
"""

from __future__ import annotations

import contextlib
import os
import signal

KILL_HOOK_ENV = "RSJAX_TEST_KILL_WORKER"


@contextlib.contextmanager
def armed(flag):
    """Workers of a cluster made inside this block carry the hook, armed by the file ``flag``."""
    import dask.config
    import distributed  # noqa: F401  (its config first: else set() below adds the "distributed"
    import pytest  # section and its exit deletes the whole section, defaults included)

    with (
        pytest.MonkeyPatch.context() as mp,
        dask.config.set({"distributed.worker.preload": [os.path.abspath(__file__)]}),
    ):
        mp.setenv(KILL_HOOK_ENV, str(flag))
        yield


def dask_setup(worker) -> None:
    """Dask's preload entry point, run once in each worker process."""
    import numpy as np

    from rsjax._sweep._store import ChunkStore

    original = ChunkStore.write_chunk

    def write_chunk(self, i, data, names=None):
        flag = os.environ.get(KILL_HOOK_ENV)
        if not flag or names is not None:
            return original(self, i, data, names)
        try:
            os.remove(flag)  # only one task can win the claim
        except FileNotFoundError:
            return original(self, i, data, names)
        garbage = dict(data, hitting_time=np.zeros_like(data["hitting_time"]))
        original(self, i, garbage, names=("hitting_time",))
        with open(flag + ".killed", "w") as f:  # who died, for the test to check
            f.write(str(os.getpid()))
        os.kill(os.getpid(), signal.SIGKILL)

    setattr(ChunkStore, "write_chunk", write_chunk)  # noqa: B010  (a method replaced in this process)
