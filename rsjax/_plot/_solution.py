"""Matplotlib figures of a Solution: the paper's Figures 1-3."""

from __future__ import annotations

import numpy as np

LABELS = ["x", "y", "$z_1$", "$z_2$", "$z_3$"]


def _axes(ax):
    if ax is not None:
        return ax
    import matplotlib.pyplot as plt

    return plt.subplots(figsize=(7, 4))[1]


def plot_solution(sol, kind: str, index=0, ax=None):
    if sol.states is None:
        raise ValueError("store_every: the trajectory was not stored; rerun with Options(store_every=m)")
    if not sol.shape:
        idx = ()
    elif np.ndim(index) == 0:
        idx = np.unravel_index(index, sol.shape)
    else:
        idx = tuple(index)
    t = sol.times[idx]
    st = sol.states[idx]
    ax = _axes(ax)
    if kind == "state":
        for i in range(5):
            ax.plot(t, st[:, i], label=LABELS[i])
        ax.set_xlabel("t [s]")
        ax.set_ylabel("state")
        ax.set_title("Time history of the state vector (Fig. 1)")
    elif kind == "controls":
        u, v = sol.controls()
        ax.plot(t, u[idx], label="u")
        ax.plot(t, v[idx], label="v")
        ax.set_xlabel("t [s]")
        ax.set_ylabel("velocity [1/s]")
        ax.set_title("Time history of the velocities (Fig. 2)")
    elif kind == "path":
        ax.plot(st[:, 0], st[:, 1], label="contact point")
        ax.plot(st[0, 0], st[0, 1], "o", label="start")
        ax.plot(st[-1, 0], st[-1, 1], "x", label="end")
        ax.set_xlabel("x")
        ax.set_ylabel("y")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title("Displacement of the rolling sphere (Fig. 3)")
    else:
        raise ValueError(f"kind: must be 'state', 'controls' or 'path', got {kind!r}")
    hit = sol.hitting_time[idx]
    if kind != "path" and np.isfinite(hit):
        ax.axvline(hit, color="k", lw=0.8, ls=":", label=f"hit {hit:.3f} s")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return ax
