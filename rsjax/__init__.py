# pyright: basic
"""rsjax: a JAX batch-analysis engine for the rolling-sphere regulator of Lee and Lin.

Public API (everything else is private):
    simulate, Options, Solution       -- the batched closed-loop engine
    plan_simulation, SimulationPlan   -- what a simulate call will do, checked before compiling
    Status                            -- how a trajectory ended (an IntEnum)
    Params, params, PAPER_X0          -- parameters (a pytree of arrays) and the paper's values
    State, vector_field, tracking_law, regulator, closed_loop, step   -- single-trajectory kernels
    Reference, PAPER, SMOOTH, custom_reference, check_reference, reference_values
    to_nilpotent, from_nilpotent      -- Remark 2's change of coordinates
    use_all_cores                     -- one XLA CPU device per core (call before any JAX work)
    enable_compilation_cache          -- keep compiled engines on disk across processes
    settle, settle_surface, sample_ics, adversarial_search, Settle, SettleSurface -- T(eps, r)
    floquet, Floquet                  -- Floquet multipliers and rates
    landscape, Landscape              -- a landscape in one call, and its result
    load_config, SweepConfig, run_sweep, best_point, plot_landscape   -- landscapes from a config
    Summary                           -- what every result's summary() returns: a dict that prints
    metric, METRICS, reduce           -- differentiable convergence metrics (pure JAX functions)
    gradient, Gradient                -- a metric's gradient over (k_u, k_v, M, T), self-checked
    NonFiniteMetric                   -- raised where a metric has no value, so no gradient (tune)
    tune, Tuning                      -- optax tuning, judged by plain simulation
    explore, Explorer                 -- an interactive study in Jupyter (pip install 'rsjax[explore]')

Process-wide settings: importing rsjax turns on JAX's float64 (jax_enable_x64) for the whole
process, which other JAX code in it then shares. The public entry points below also run under
JAX's x64 context of their own (rsjax._precision), and the engine enters it on its own compile
threads and calls, so the engine computes in float64 whatever the setting; the switch stays until
every pure-JAX path of the package and its tests is shown to run without it. The engine's
compilations get XLA:CPU's
multi-output fusion through a hook into JAX's private compile path (rsjax._engine._fusion);
RSJAX_FUSION=off in the environment leaves JAX's compile path untouched (the same numbers, slower).
"""

# first of all: Ctrl-C in the CLI is one line and exit 130 from its first instant (rsjax._interrupt)
from . import _interrupt as _interrupt

_interrupt.install()

import jax as _jax

# float64 is the package default: set at the package's entry point, as JAX requires.
_jax.config.update("jax_enable_x64", True)

from ._coordinates import from_nilpotent, nilpotent_vector_field, to_nilpotent  # noqa: E402
from ._explore import Explorer, explore  # noqa: E402
from ._floquet import Floquet, floquet  # noqa: E402
from ._gradient import Gradient, NonFiniteMetric, gradient  # noqa: E402
from ._ics import sample_ics  # noqa: E402
from ._landscape import Landscape, landscape  # noqa: E402
from ._laws import closed_loop, regulator, tracking_law  # noqa: E402
from ._metrics import METRICS, metric, reduce  # noqa: E402
from ._model import State, bracket, lyapunov, norm2, tracking_error, vector_field  # noqa: E402
from ._options import Options  # noqa: E402
from ._params import PAPER_VALUES, PAPER_X0, Params, params  # noqa: E402
from ._precision import scoped as _scoped  # noqa: E402  (after every name it wraps)
from ._precision import scoped_methods as _scoped_methods  # noqa: E402
from ._reference import (  # noqa: E402
    PAPER,
    SMOOTH,
    Reference,
    RefValues,
    check_reference,
    custom_reference,
    reference_values,
)
from ._runtime import enable_compilation_cache, use_all_cores  # noqa: E402
from ._settle import Settle, adversarial_search, settle  # noqa: E402
from ._simulate import SimulationPlan, plan_simulation, simulate  # noqa: E402
from ._solution import Solution  # noqa: E402
from ._status import Status  # noqa: E402
from ._steppers import step  # noqa: E402
from ._summary import Summary  # noqa: E402
from ._surface import SettleSurface, settle_surface  # noqa: E402
from ._sweep import SweepConfig, best_point, load_config, run_sweep  # noqa: E402
from ._sweep._figures import plot_landscape  # noqa: E402
from ._tune import Tuning, tune  # noqa: E402
from ._version import __version__  # noqa: E402, F401  (the package metadata's)

# float64 inside rsjax's own calls, whatever the caller's JAX is set to (rsjax._precision): the
# entry points that compute (settle, settle_surface, adversarial_search, landscape, gradient, tune
# and explore carry it where they are defined, so that internal callers get it too); the kernels,
# the coordinates and rsjax.metric's functions are pure JAX a caller composes in their own trace,
# at its precision
simulate = _scoped(simulate)
plan_simulation = _scoped(plan_simulation)
floquet = _scoped(floquet)
run_sweep = _scoped(run_sweep)
custom_reference = _scoped(custom_reference)
check_reference = _scoped(check_reference)
reference_values = _scoped(reference_values)
_scoped_methods(Solution, ("with_trajectory", "plot", "controls"))
_scoped_methods(SimulationPlan, ("run",))

__all__ = [
    "simulate",
    "plan_simulation",
    "SimulationPlan",
    "Options",
    "Solution",
    "Status",
    "Params",
    "params",
    "PAPER_X0",
    "PAPER_VALUES",
    "State",
    "vector_field",
    "tracking_law",
    "regulator",
    "closed_loop",
    "step",
    "bracket",
    "lyapunov",
    "norm2",
    "tracking_error",
    "Reference",
    "RefValues",
    "PAPER",
    "SMOOTH",
    "custom_reference",
    "check_reference",
    "reference_values",
    "to_nilpotent",
    "from_nilpotent",
    "nilpotent_vector_field",
    "use_all_cores",
    "enable_compilation_cache",
    "settle",
    "settle_surface",
    "sample_ics",
    "adversarial_search",
    "Settle",
    "SettleSurface",
    "floquet",
    "Floquet",
    "load_config",
    "SweepConfig",
    "run_sweep",
    "best_point",
    "plot_landscape",
    "landscape",
    "Landscape",
    "Summary",
    "metric",
    "METRICS",
    "reduce",
    "gradient",
    "Gradient",
    "NonFiniteMetric",
    "tune",
    "Tuning",
    "explore",
    "Explorer",
]
