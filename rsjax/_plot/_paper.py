"""Section IV of the paper reproduced: initial condition (0, 0, 0, -1, 1), the values (18), the
reference (5)-(8), and Figures 1-3."""

from __future__ import annotations

import os

import numpy as np

from .._params import PAPER_X0, params
from .._simulate import Options, simulate

FIGURES = {"state": "fig1_state.png", "controls": "fig2_velocities.png", "path": "fig3_displacement.png"}


def reproduce(out_dir: str = "out/paper", tf: float = 200.0, dt: float = 0.01, store_every: int = 5) -> dict:
    """Run Section IV and write Figures 1-3 as PNG files into ``out_dir``. Returns a dict with the
    hitting time, status, final state, peak controls and the figure paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    try:
        os.makedirs(out_dir, exist_ok=True)
    except OSError as e:
        raise ValueError(f"--out: cannot create {out_dir!r}: {e.strerror}") from None
    if not os.access(out_dir, os.W_OK):
        raise ValueError(f"--out: {out_dir!r} is not writable")
    sol = simulate(np.asarray(PAPER_X0), params(), tf=tf, dt=dt,
                   options=Options(store_every=store_every))
    paths = []
    for kind, name in FIGURES.items():
        fig, ax = plt.subplots(figsize=(7, 4))
        sol.plot(kind, ax=ax)
        fig.tight_layout()
        path = os.path.join(out_dir, name)
        fig.savefig(path, dpi=120)
        plt.close(fig)
        paths.append(path)
    d = sol.to_dict()
    return {
        "initial_state": list(PAPER_X0),
        "params": {k: float(v) for k, v in params()._asdict().items()},
        "hitting_time": d["hitting_time"][0],
        "status": d["status"][0],
        "final_state": d["final_state"][0],
        "final_norm": float(np.linalg.norm(sol.final_state)),
        "peak_u": d["peak_u"][0],
        "peak_v": d["peak_v"][0],
        "effort": d["effort"][0],
        "figures": paths,
        "config": sol.config,
    }
