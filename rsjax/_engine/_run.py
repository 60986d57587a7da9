"""The engine's entries: a flat batch through a stepper and the driver, in JAX's float64 (whatever the
process's own setting), and the certified runs of simulate (rsjax._engine._certify)."""

from __future__ import annotations

import jax
import numpy as np

from .._options import Options
from .._params import Params
from ._adaptive import PairRun
from ._certify import Certified, certify_tol, recheck
from ._config import EngineConfig
from ._drive import drive
from ._result import EngineResult
from ._schedule import Schedule


def _lanes(prm: Params, idx) -> Params:
    """The parameters of the lanes ``idx`` (flat arrays)."""
    return Params(*(a[idx] for a in prm))


def _devices(n_dev: int | None) -> int:
    return n_dev or len(jax.devices())


def run(cfg: EngineConfig, x0, prm: Params, n_p: int, tf: float, n_dev: int | None = None) -> EngineResult:
    """The fixed step over flat lanes x0 (N, 5), prm a dict of (N,) arrays k_u, k_v, M, T, eps, with
    n_p steps per period, to the horizon tf. Every batch shares the kernels' fixed sizes."""
    with jax.enable_x64(True):
        return drive(Schedule(cfg, np.asarray(x0, np.float64), prm, n_p, tf, _devices(n_dev)))


def run_pair(
    cfg: EngineConfig, x0, prm: Params, tf: float, atol, rtol, n_dev: int | None = None, hcap=None
) -> EngineResult:
    """The embedded pair over flat lanes at absolute and relative tolerances atol, rtol (per lane)
    and longest steps hcap (per lane, as fractions of T)."""
    with jax.enable_x64(True):
        return drive(PairRun(cfg, np.asarray(x0, np.float64), prm, tf, atol, rtol, _devices(n_dev), hcap))


def _pair_runner(cfg: EngineConfig, x0, prm: Params, tf: float, n_dev):
    def go(idx, rtol, hcap=None):
        sub = _lanes(prm, idx)
        return run_pair(cfg, x0[idx], sub, tf, rtol * sub.eps, rtol, n_dev, hcap)

    return go


def certify_fixed(
    cfg: EngineConfig, x0, prm: Params, res: EngineResult, tf: float, options: Options
) -> Certified:
    """The fixed step's answer ``res`` certified: the lanes it cannot vouch for refined on the pair."""
    x0 = np.asarray(x0, np.float64)

    def certified(idx, tol):
        return run_tol(cfg, x0[idx], _lanes(prm, idx), tf, tol, options)

    return recheck(res, prm, cfg.method, options, certified)


def run_tol(cfg: EngineConfig, x0, prm: Params, tf: float, tol, options: Options) -> Certified:
    """simulate(tol=)'s run: the pair to tol (a number, or one per lane), with its certificate."""
    pair = _pair_runner(cfg, np.asarray(x0, np.float64), prm, tf, options.devices)
    return certify_tol(pair, prm, tol, cfg.pair, options)
