"""Matplotlib figures of a Solution: the paper's Figures 1-3."""

from __future__ import annotations

import numpy as np

LABELS = ["x", "y", "$z_1$", "$z_2$", "$z_3$"]


def _axes(ax):
    if ax is not None:
        return ax
    import matplotlib.pyplot as plt

    return plt.subplots(figsize=(7, 4))[1]


KINDS = ("state", "controls", "path", "norm")


def plot_solution(sol, kind: str, index=0, ax=None):
    if kind not in KINDS:
        raise ValueError(f"kind: must be one of {', '.join(KINDS)}, got {kind!r}")
    sol = sol.with_trajectory(index)  # stored, or that one trajectory rerun with storing
    idx = ()
    t = sol.times[idx]
    st = sol.states[idx]
    ax = _axes(ax)
    if kind == "state":
        for i in range(5):
            ax.plot(t, st[:, i], label=LABELS[i])
        ax.set_xlabel("t [s]")
        ax.set_ylabel("state x^ [1] (x, y in sphere radii)")
        ax.set_title("Time history of the state vector (Fig. 1)")
    elif kind == "controls":
        u, v = sol.controls()  # what the closed loop applied: zero from the hitting time on
        ax.plot(t, u[idx], label="u (16), applied")
        ax.plot(t, v[idx], label="v (17), applied")
        ax.set_xlabel("t [s]")
        ax.set_ylabel("velocity [rad s-1]")
        ax.set_title("Time history of the velocities (Fig. 2); zero once |x^| < eps")
    elif kind == "path":
        ax.plot(st[:, 0], st[:, 1], label="contact point", zorder=1)
        last = np.flatnonzero(np.isfinite(st[:, 0]))[-1]
        # drawn above the curve, which passes through both
        ax.plot(st[0, 0], st[0, 1], "o", ms=8, mfc="w", mec="g", mew=2, label="start", zorder=3)
        ax.plot(st[last, 0], st[last, 1], "X", ms=9, mfc="r", mec="k", label="end", zorder=3)
        ax.set_xlabel("x [1] (sphere radii)")
        ax.set_ylabel("y [1] (sphere radii)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title("Displacement of the rolling sphere (Fig. 3)")
    else:  # norm
        eps = float(np.asarray(sol.params["eps"])[idx])
        ax.semilogy(t, np.linalg.norm(st, axis=-1), label="|x^(t)|")
        ax.axhline(eps, color="r", lw=1, ls="--", label=f"eps = {eps:g}")
        ax.set_xlabel("t [s]")
        ax.set_ylabel("|x^(t)| [1]")
        ax.set_title("Distance to the origin, log scale (Theorems 1-2)")
    hit = sol.hitting_time[idx]
    if kind != "path" and np.isfinite(hit):
        ax.axvline(hit, color="k", lw=0.8, ls=":", label=f"hit {hit:.3f} s")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return ax.figure


def plot_overview(sol, index=0):
    """The state, log |x^(t)| against eps and the controls of one trajectory, as one Figure."""
    import matplotlib.pyplot as plt

    sol = sol.with_trajectory(index)
    index = 0
    fig, axes = plt.subplots(3, 1, figsize=(8, 9), sharex=True)
    for ax, kind in zip(axes, ("state", "norm", "controls")):
        plot_solution(sol, kind, index, ax)
    for ax in axes[:-1]:
        ax.set_xlabel("")
    fig.tight_layout()
    return fig
