"""Layout: flat host arrays in, the schedule's lanes, results out in input order."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from .._model import State
from ._config import CONVERGED, RUNNING, SHARED, Const, EngineConfig, Lane
from ._schedule import Schedule


def lanes_for(cfg: EngineConfig, x0: np.ndarray, prm: dict, n_p: int, tf: float):
    """Flat host lanes for the schedule: x0 (N, 5); prm a dict of (N,) float64 arrays k_u, k_v, M, T,
    eps. Returns (cfg, lane, const, h, nsteps). Where every lane has the same parameters they are
    passed as scalars (EngineConfig.shared)."""
    dtype = np.dtype(cfg.dtype)
    n = x0.shape[0]
    shared = cfg.shared and all(np.all(prm[k] == prm[k][0]) for k in ("k_u", "k_v", "M", "T", "eps"))
    cfg = dataclasses.replace(cfg, shared=bool(shared))
    h = prm["T"] / n_p
    nsteps = np.ceil(tf / h - 1e-9).astype(np.int64)
    with np.errstate(over="ignore"):  # a state too large to square fails at its first step
        n2_0 = (x0**2).sum(axis=1)
    inside0 = n2_0 < prm["eps"] ** 2
    status0 = np.where(inside0, CONVERGED, RUNNING).astype(np.int8)
    zeros = np.zeros(n, dtype)
    lane = Lane(
        s=State(*(x0[:, i].astype(dtype) for i in range(5))),
        status=status0,
        hit_k=np.where(inside0, -2, -1).astype(np.int32),
        n2max=n2_0.astype(dtype),
        peak_u=zeros.copy(),
        peak_v=zeros.copy(),
        effort=zeros.copy(),
        careful=np.zeros(n, bool),
        hit_t0=zeros.copy(),
        hit_h=zeros.copy(),
        hit_w=np.zeros(n, bool),
        w_used=np.zeros(n, bool),
        prior=np.full(n, np.inf, dtype),
        g_prev=np.full(n, np.inf, dtype),
        d_prev=zeros.copy(),
        s_prev=State(*(x0[:, i].astype(dtype) for i in range(5))),
        effort_prev=zeros.copy(),
    )
    const = Const(
        k_u=prm["k_u"].astype(dtype),
        k_v=prm["k_v"].astype(dtype),
        M=prm["M"].astype(dtype),
        T=prm["T"].astype(dtype),
        eps2=(prm["eps"] ** 2).astype(dtype),
        h=h.astype(dtype),
        nsteps=nsteps.astype(np.int32),
        vmax=(0.5 * n2_0 * (1 + cfg.v_rtol) + 1e-300).astype(dtype),
    )
    if shared:
        const = const._replace(**{f: np.asarray(getattr(const, f)[0]) for f in SHARED})
    return cfg, lane, const, h, nsteps


def run(
    cfg: EngineConfig,
    x0: np.ndarray,
    prm: dict,
    n_p: int,
    tf: float,
    n_dev: int | None = None,
) -> dict:
    """Run the engine on flat lanes; returns a dict of host arrays in input order. Every batch
    shares the kernels' fixed sizes, whatever its own."""
    n_dev = n_dev or len(jax.devices())
    n = x0.shape[0]
    cfg, lane, const, h, nsteps = lanes_for(cfg, np.asarray(x0, np.float64), prm, n_p, tf)
    res = Schedule(cfg, lane, const, n_p, n_dev).run(int(nsteps.max()) if n else 0)
    res = {k: np.array(v) for k, v in res.items()}
    if not cfg.records:
        for k in ("n2max", "peak_u", "peak_v", "effort"):
            res[k] = np.full(n, np.nan)
    res["h"] = h
    res["nsteps"] = nsteps
    return res
