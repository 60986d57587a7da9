"""Figures of a tuning run (rsjax.tune): its path in the (M, T) and (k_u, k_v) planes."""

from __future__ import annotations

import numpy as np

from .._params import GAINS as THETA
from ._grid import cell_edges, is_log

PLANES = (("M", "T", "M [rad s-1]", "T [s]"), ("k_u", "k_v", "k_u [s-1]", "k_v [s-1]"))


def landscape_plane(landscape) -> int:
    """Which of PLANES a sweep Dataset covers, or ValueError naming ``landscape``: checked before
    a tuning run that is to be drawn on it, not after."""
    varying = {k for k in THETA if landscape.sizes.get(k, 1) > 1}
    under = next((i for i, pl in enumerate(PLANES) if varying == set(pl[:2])), None)
    if under is None:
        raise ValueError(f"landscape: needs a sweep over exactly (M, T) or (k_u, k_v), got {sorted(varying)}")
    return under


def plot_tuning_path(res, landscape=None, ax=None):
    """The optimisation path in the (M, T) and (k_u, k_v) planes (two axes, ``ax`` a pair where
    given), over ``landscape``'s worst hitting time where it is a 2-D sweep of one of those
    planes. Returns the Figure."""
    import matplotlib.pyplot as plt

    if ax is None:
        _, ax = plt.subplots(1, 2, figsize=(10, 4))
    h = {k: np.array([s[k] for s in res.history]) for k in THETA}
    planes = PLANES
    under = None
    if landscape is not None:
        under = landscape_plane(landscape)
        xk, yk = planes[under][:2]
        worst = landscape["hitting_time_max"].squeeze(drop=True).transpose(yk, xk)
        xv, yv = landscape[xk].values, landscape[yk].values
        # each cell centred on its grid value in the axis's own scale (a log axis where the grid
        # is log-spaced), as the landscape's own figures draw it
        mesh = ax[under].pcolormesh(
            cell_edges(xv), cell_edges(yv), worst.values, shading="flat", cmap="viridis"
        )
        ax[under].set_xscale("log" if is_log(xv) else "linear")
        ax[under].set_yscale("log" if is_log(yv) else "linear")
        plt.colorbar(mesh, ax=ax[under], label="worst hitting time on the sweep's ICs [s]")
    for i, (a, (xk, yk, xl, yl)) in enumerate(zip(ax, planes)):
        a.plot(h[xk], h[yk], "w.-" if i == under else "k.-", lw=1)
        a.plot(h[xk][0], h[yk][0], "ro", label="start")
        a.plot(h[xk][res.final_step], h[yk][res.final_step], "r*", ms=12, label="result")
        a.set_xlabel(xl)
        a.set_ylabel(yl)
        a.legend(loc="best", fontsize=8)
    ax[0].set_title("tuning path, (M, T)")
    ax[1].set_title("tuning path, (k_u, k_v)")
    return ax[0].figure
