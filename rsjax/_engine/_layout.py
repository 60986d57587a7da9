"""Layout: flat host arrays in, padded per-device lanes out, and back in input order."""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._model import State
from ._compile import compiled
from ._config import CONVERGED, RUNNING, SHARED, Const, EngineConfig, Lane


def block_size(n: int, n_dev: int, block: int) -> int:
    """The block: the configured size, or the next power of two above the lanes per device."""
    per_dev = -(-n // n_dev)
    return min(block, 1 << max(3, (per_dev - 1).bit_length()))


class Prepared(NamedTuple):
    fn: object       # the jitted, sharded engine for this configuration
    args: tuple      # its device arguments
    finish: object   # device output -> dict of host arrays in input order


def prepare(cfg: EngineConfig, x0: np.ndarray, prm: dict, n_p: int, tf: float,
            n_dev: int | None = None, lanes: int | None = None) -> Prepared:
    """Lay out flat lanes for the engine. x0: (N, 5); prm: dict of (N,) float64 arrays k_u, k_v,
    M, T, eps. Lanes are padded to at least ``lanes`` (so batches of different sizes can share one
    compiled program), then per device to whole blocks; padding lanes are never active.
    Every device is used, also by a batch with fewer lanes than devices: a batch on one device would
    compile to another program (shard_map over one device is inlined) whose last bits differ, so a
    lane's result would depend on the size of its batch.
    Where every lane has the same parameters they are passed as scalars (EngineConfig.shared)."""
    dtype = jnp.dtype(cfg.dtype)
    n = x0.shape[0]
    shared = cfg.shared and all(np.all(prm[k] == prm[k][0]) for k in ("k_u", "k_v", "M", "T", "eps"))
    n_dev = n_dev or len(jax.devices())
    n_lanes = max(n, lanes or 0)
    B = block_size(n_lanes, n_dev, cfg.block)
    cfg = dataclasses.replace(cfg, block=B, shared=bool(shared))
    per_dev = -(-(-(-n_lanes // n_dev)) // B) * B
    pad = per_dev * n_dev - n
    x0p = np.concatenate([x0, np.repeat(x0[:1], pad, axis=0)]) if pad else x0
    prm = {k: np.concatenate([v, np.repeat(v[:1], pad)]) if pad else v for k, v in prm.items()}
    h = prm["T"] / n_p
    nsteps = np.ceil(tf / h - 1e-9).astype(np.int64)
    if pad:
        nsteps[n:] = 0
    with np.errstate(over="ignore"):   # a state too large to square fails at its first step
        n2_0 = (x0p ** 2).sum(axis=1)
    rtol = cfg.v_rtol
    inside0 = n2_0 < prm["eps"] ** 2
    # padding lanes start "converged" (with no step to locate), so they are never active
    status0 = np.where(inside0 | (np.arange(len(h)) >= n), CONVERGED, RUNNING).astype(np.int8)
    as_ = functools.partial(jnp.asarray, dtype=dtype)
    zeros = np.zeros(len(h))
    lane = Lane(
        s=State(*(as_(x0p[:, i]) for i in range(5))),
        status=jnp.asarray(status0), hit_k=jnp.asarray(np.where(status0 == CONVERGED, -2, -1).astype(np.int32)),
        n2max=as_(n2_0), peak_u=as_(zeros), peak_v=as_(zeros), effort=as_(zeros),
        careful=jnp.zeros(len(h), bool), hit_t0=as_(zeros), hit_h=as_(zeros), hit_w=jnp.zeros(len(h), bool),
        w_used=jnp.zeros(len(h), bool),
        prior=as_(np.full(len(h), np.inf)), g_prev=as_(np.full(len(h), np.inf)), d_prev=as_(zeros),
    )
    const = Const(k_u=as_(prm["k_u"]), k_v=as_(prm["k_v"]), M=as_(prm["M"]), T=as_(prm["T"]),
                  eps2=as_(prm["eps"] ** 2), h=as_(h), nsteps=jnp.asarray(nsteps.astype(np.int32)),
                  vmax=as_(0.5 * n2_0 * (1 + rtol) + 1e-300))
    if shared:
        const = const._replace(**{f: getattr(const, f)[0] for f in SHARED})
    args = (lane, const, jnp.asarray(n_p, jnp.int32), jnp.asarray(int(nsteps.max()), jnp.int32),
            as_(1.0))

    def finish(out):
        out = {k: np.asarray(v) for k, v in out.items()}
        # lanes were permuted on the device; ids are positions within each device's shard
        ids = out.pop("ids").astype(np.int64) + np.repeat(np.arange(n_dev) * per_dev, per_dev)
        res = {}
        for k, v in out.items():
            back = np.empty_like(v)
            back[..., ids] = v
            res[k] = back[..., :n]
        if not cfg.records:
            for k in ("n2max", "peak_u", "peak_v", "effort"):
                res[k] = np.full(n, np.nan)
        res["h"] = h[:n]
        res["nsteps"] = nsteps[:n]
        return res

    return Prepared(compiled(cfg, n_dev), args, finish)


def run(cfg: EngineConfig, x0: np.ndarray, prm: dict, n_p: int, tf: float, n_dev: int | None = None,
        lanes: int | None = None):
    """Run the engine on flat lanes (see prepare); returns a dict of host arrays in input order."""
    p = prepare(cfg, x0, prm, n_p, tf, n_dev, lanes)
    return p.finish(p.fn(*p.args))
