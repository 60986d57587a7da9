"""Section IV of the paper reproduced (rsjax paper): initial condition (0, 0, 0, -1, 1), the values
(18), the reference (5)-(8), and Figures 1-3."""

from __future__ import annotations

import os

import numpy as np

from .._checks import writable
from .._options import DT, Options
from .._params import PAPER_X0, params
from .._plot._paper import check_formats, save_figures
from .._simulate import simulate

PAPER_TF = 200.0  # s: Section IV's run enters the ball at 137.9 s; its figures end here


def reproduce(
    out_dir: str = "out/paper", tf: float = PAPER_TF, dt: float = DT, store_every: int = 5, formats=("png",)
) -> dict:
    """Run Section IV and write Figures 1-3 (and |x^(t)| against eps) into ``out_dir``, one file
    per format in ``formats`` (png, pdf, svg). Returns a dict with the hitting time, status, final
    state, peak controls and the figure paths. Uses matplotlib's current backend."""
    check_formats(formats)
    writable(os.path.join(out_dir, "figure.png"), "plots")
    sol = simulate(np.asarray(PAPER_X0), params(), tf=tf, dt=dt, options=Options(store_every=store_every))
    paths = save_figures(sol, out_dir, formats)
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
