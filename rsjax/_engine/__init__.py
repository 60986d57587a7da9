"""The batched layer: the one place where single-trajectory functions are vmapped, chunked,
early-exited and sharded over devices.

Every trajectory ("lane") has its own step h = T / n_p, where n_p, the number of steps per period,
is shared by the whole batch. The reference shape is then evaluated once per step for all lanes (as
one table per chunk of steps) and scaled per lane by M and T. Each device (shard_map) runs its own
loop over its lanes, kept sorted with the active ones first and stepped in blocks, so finished
trajectories cost nothing. Steps run in chunks. A chunk first runs the plain fixed step (the fast
path) while bounding every active lane's stiffness and how close |x^| can come to eps between grid
points; a lane whose bound times h passed the stability limit, or that came within WINDOW of eps,
has its chunk discarded and rerun (with the other such lanes of its block) on the careful path: each
step split into explicit substeps bounded by the local gain, or Rosenbrock-W steps where the gain is
large (rsjax._rosenbrock), with entries into the ball looked for inside every substep (the fast
path sees them at grid points only). Results are accumulated on the fly, so memory does not grow
with the number of steps. The program is compiled with XLA:CPU's multi-output fusion where _fusion
can ask for it, so each step's outputs are computed once; it therefore holds no scatter.
"""

from .._margins import WINDOW
from ._compile import built, compiles, fusion_mode, kernel, size_of
from ._config import CONVERGED, FAILED, NOT_CONVERGED, RUNNING, EngineConfig
from ._kernels import store_slots
from ._layout import run

__all__ = [
    "EngineConfig",
    "run",
    "kernel",
    "built",
    "compiles",
    "size_of",
    "store_slots",
    "fusion_mode",
    "WINDOW",
    "RUNNING",
    "CONVERGED",
    "FAILED",
    "NOT_CONVERGED",
]
