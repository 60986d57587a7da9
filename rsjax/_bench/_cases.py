"""The benchmark's standard case and the machine it ran on: every ratio is reported beside the CPU."""

from __future__ import annotations

import platform
import time
from typing import Any

from .._runtime import usable_cores

PAPER_CASE = dict(k_u=3.0, k_v=4.0, M=1.5, T=6.0, eps=0.05)  # the paper's parameters (18)


def standard_case(quick: bool = False) -> dict:
    return dict(n=1024 if quick else 4096, dt=0.01, tf=60.0 if quick else 300.0, seed=0, **PAPER_CASE)


def machine() -> dict:
    info = {"platform": platform.platform(), "python": platform.python_version(), "cores": usable_cores()}
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name") and "cpu" not in info:
                    info["cpu"] = line.split(":", 1)[1].strip()
                if line.startswith("flags") and "vector_extensions" not in info:
                    flags = line.split(":", 1)[1].split()
                    # the SIMD width XLA can use decides the ratios: name it beside every ratio
                    info["vector_extensions"] = sorted(
                        f for f in flags if f.startswith(("avx", "sse4", "fma"))
                    )
    except OSError:
        pass
    try:
        import jax

        info["jax"] = jax.__version__
        from .._engine import fusion_mode

        info["xla_fusion"] = fusion_mode()  # "multi-output", or "barriers" where the option is missing
        from .._engine._fusion import prefer_vector_width

        info["prefer_vector_width"] = prefer_vector_width()  # what the engine asks XLA for
    except ImportError:
        pass
    return info


def timed(fn) -> tuple[float, Any]:
    """(the seconds ``fn()`` took, what it returned)."""
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out
