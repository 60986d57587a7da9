"""The batched layer: the one place where single-trajectory functions are vmapped and sharded over
devices, as a few small kernels fed by one host driver (rsjax._engine._drive).

Two steppers share the driver, the compilation (rsjax._engine._compile: every kernel a KernelSpec,
built once per configuration and capacity), the result (EngineResult) and the certificate
(rsjax._engine._certify):

- the fixed step (rsjax._engine._schedule): every lane steps at h = T / n_p, n_p shared by the
  batch; the reference shape is evaluated once per segment of steps for all lanes. Each segment,
  the fast kernel takes the plain step for the lanes still running, tests the step before each
  step for a dip into the ball between its grid points, and flags the lanes whose stiffness bound
  times h passed the limit; only those rerun the segment on the careful kernel (explicit substeps
  bounded by the local gain) or the stiff one (Rosenbrock-W steps). At the end the locate kernel
  finds where in its entering step each converged lane entered.
- the embedded pair (rsjax._engine._adaptive, _adaptive_lane, _pairs): every lane has its own time
  and adaptive step, and steps onto its events.

Each kernel has a few fixed sizes, each built the first time a lane needs it, so new batch sizes or
values never compile. The kernels are compiled with XLA:CPU's multi-output fusion where _fusion
can ask for it, so each step's outputs are computed once; they therefore hold no scatter.
"""

from .._margins import WINDOW
from . import _adaptive, _kernels  # noqa: F401 - they register their kernels
from ._adaptive import key_of as pair_config
from ._adaptive import start_shape
from ._adaptive_lane import H_MAX
from ._certify import Certified
from ._compile import built, compile_times, compiles, fusion_mode, kernel, size_of
from ._config import CONVERGED, FAILED, NOT_CONVERGED, RUNNING, EngineConfig
from ._kernels import store_slots
from ._result import EngineResult
from ._run import certify_fixed, run, run_pair, run_tol

__all__ = [
    "EngineConfig",
    "EngineResult",
    "Certified",
    "run",
    "run_pair",
    "run_tol",
    "certify_fixed",
    "H_MAX",
    "pair_config",
    "start_shape",
    "kernel",
    "built",
    "compiles",
    "compile_times",
    "size_of",
    "store_slots",
    "fusion_mode",
    "WINDOW",
    "RUNNING",
    "CONVERGED",
    "FAILED",
    "NOT_CONVERGED",
]
