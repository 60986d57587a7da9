"""A benchmark worker: ``python -m rsjax._bench NAME CASE_JSON [EXTRA]`` (see _run._spawn)."""

import sys

from ._run import _worker_main

_worker_main(sys.argv[1], sys.argv[2], sys.argv[3] if len(sys.argv) > 3 else None)
