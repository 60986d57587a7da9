"""Compilation: the device loop sharded over a mesh of local devices, jitted with the fusion hook's
options (rsjax._engine._fusion)."""

from __future__ import annotations

import dataclasses
import functools

import jax
import numpy as np
from jax.sharding import Mesh, PartitionSpec as P

from ._fusion import MOF_KEY, multi_output_fusion, prefer_vector_width
from ._config import SHARED, Const, EngineConfig
from ._loop import _device_run


@functools.lru_cache(maxsize=64)
def compiled(cfg: EngineConfig, n_dev: int):
    mof = multi_output_fusion()
    cfg = dataclasses.replace(cfg, barriers=not mof)
    devices = np.array(jax.devices()[:n_dev])
    mesh = Mesh(devices, ("lanes",))
    lanes = P("lanes")
    out_specs = dict(state=P(None, "lanes"), status=lanes, hit_k=lanes, tau_hit=lanes, effort=lanes,
                     entry_n2=lanes, prior_n2=lanes, w_used=lanes,
                     n2max=lanes, peak_u=lanes, peak_v=lanes, periods=P(None, "lanes"),
                     store=P(None, None, "lanes"), ids=lanes)
    one = P()
    c_specs = Const(*(one if cfg.shared and f in SHARED else lanes for f in Const._fields))
    fn = jax.shard_map(functools.partial(_device_run, cfg), mesh=mesh,
                       in_specs=(lanes, c_specs, one, one, one), out_specs=out_specs, check_vma=False)
    options = {MOF_KEY: True} if mof else {}
    if prefer_vector_width():
        options["xla_cpu_prefer_vector_width"] = prefer_vector_width()
    return jax.jit(fn, compiler_options=options or None)


def fusion_mode() -> str:
    """How the engine is compiled here: "multi-output" (XLA's multi-output fusion) or "barriers"."""
    return "multi-output" if multi_output_fusion() else "barriers"



def compiles() -> int:
    """How many engine programs this process has built: each new EngineConfig or device count builds
    one; new parameter values or initial conditions never do."""
    return compiled.cache_info().misses
