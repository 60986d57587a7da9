"""The batched layer: the one place where single-trajectory functions are vmapped and sharded over
devices, as a few small kernels fed by a host schedule (rsjax._engine._schedule).

Every trajectory ("lane") has its own step h = T / n_p, where n_p, the number of steps per period,
is shared by the whole batch; the reference shape is evaluated once per segment of steps for all
lanes (one table) and scaled per lane by M and T. Each segment, the fast kernel (_kernels.fast)
takes the plain fixed step for the lanes still running, tests the step before each step for a dip
into the ball between its grid points, and flags the lanes whose stiffness bound times h passed the
limit; only those rerun the segment on the careful kernel (explicit substeps bounded by the local
gain) or the stiff one (Rosenbrock-W steps, rsjax._rosenbrock). At the end the locate kernel finds
where in its entering step each converged lane entered. Each kernel has a few fixed sizes (the fast
one three, the others one), each built the first time a lane needs it (_compile), so new batch
sizes or values never compile. Results are accumulated on the fly, so memory does not grow with the
number of steps. The kernels are compiled
with XLA:CPU's multi-output fusion where _fusion can ask for it, so each step's outputs are
computed once; they therefore hold no scatter.

simulate(tol=) takes another path (run_tol: _tol, _adaptive, _adaptive_lane, _pairs): every lane
has its own time and adaptive step from an embedded pair, one kernel of one size steps the lanes
still running, and a second, coarser run certifies the answer.
"""

from .._margins import WINDOW
from ._adaptive import MAX_ATTEMPTS
from ._adaptive_lane import H_MAX
from ._compile import built, compiles, fusion_mode, kernel, size_of
from ._config import CONVERGED, FAILED, NOT_CONVERGED, RUNNING, EngineConfig
from ._kernels import store_slots
from ._layout import run
from ._tol import run as run_tol

__all__ = [
    "EngineConfig",
    "run",
    "run_tol",
    "MAX_ATTEMPTS",
    "H_MAX",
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
