"""Figures of a landscape Dataset (rsjax.run_sweep)."""

from __future__ import annotations

import json
import os

import numpy as np

from .._params import GAINS as GRID_KEYS
from .._params import PAPER_VALUES
from ._grid import cell_edges, is_log
from ._paper import check_formats


def _title(ds, shown) -> str:
    """eps, tf, the number of initial conditions and the grid values held fixed in a plot."""
    run = json.loads(ds.attrs["config"])["run"] if "config" in ds.attrs else {}
    fixed = ", ".join(f"{k}={float(ds[k].values[0]):g}" for k in GRID_KEYS if k not in shown)
    return (
        f"eps={run.get('eps', float('nan')):g}, tf={run.get('tf', float('nan')):g} s, "
        f"{ds.sizes['ic']} ICs" + (f", {fixed}" if fixed else "")
    )


def _save(fig, out_dir, name, formats, paths):
    for ext in formats:
        paths.append(os.path.join(out_dir, f"{name}.{ext}"))
        fig.savefig(paths[-1], dpi=110, bbox_inches="tight")


def _log_axes(ax, ds, a, b=None):
    for name, setter in ((a, ax.set_xscale), (b, ax.set_yscale)):
        if name is not None and is_log(ds[name].values):  # a log-spaced axis reads better so
            setter("log")


def _axis_label(k):
    from .._cf import units

    return f"{k} [{units(k)}]"


def figure_axes(ds) -> list:
    """The grid axes of each of a landscape's figures: (K,) where one grid axis varies, else
    (A, B) for each pair of varying axes (A before B in (k_u, k_v, M, T)). The figure of axes
    ``a`` is named ``"landscape_" + "_".join(a)``."""
    varying = [k for k in GRID_KEYS if ds.sizes[k] > 1]
    if len(varying) == 1:
        return [(varying[0],)]
    return [(a, b) for i, a in enumerate(varying) for b in varying[i + 1 :]]


def landscape_figures(ds, best: dict, interval: tuple[float, float], only=None):
    """Yields (name, Figure) for each of figure_axes(ds), or for the one of axes ``only``: a line
    plot of the worst case against the one varying axis (with each point's q90 interval), else a
    heatmap per pair of varying axes (facets over the others). ``best``: a best_point dict;
    ``interval``: the (quantile, confidence) of the dataset's q90 interval. A heatmap's cells are
    centred on their grid values in the axis's own scale (rsjax._plot._grid.cell_edges)."""
    import matplotlib.pyplot as plt

    quantile, confidence = interval
    varying = [k for k in GRID_KEYS if ds.sizes[k] > 1]
    worst = ds["hitting_time_max"]
    if len(varying) == 1:
        k = varying[0]
        if only not in (None, (k,)):
            return
        fig, ax = plt.subplots(figsize=(6, 4))
        ax.plot(ds[k], worst.squeeze(), "o-", label="worst case (max over ICs)")
        if "hitting_time_q90" in ds:
            q = ds["hitting_time_q90"].squeeze().values
            lo = ds["hitting_time_q90_low"].squeeze().values
            hi = ds["hitting_time_q90_high"].squeeze().values
            hi = np.where(np.isfinite(hi), hi, q)  # an unbounded end is not drawn
            ok = np.isfinite(q)
            ax.errorbar(
                ds[k].values[ok],
                q[ok],
                yerr=[q[ok] - lo[ok], np.maximum(hi[ok] - q[ok], 0)],
                fmt="s",
                ms=3,
                color="gray",
                capsize=2,
                label=f"q{quantile:g}, {confidence:.0%} interval",
            )
        beyond = ~np.isfinite(worst.squeeze().values)
        if beyond.any():  # a worst case beyond tf has no height: said on the axis, not drawn as one
            for x in ds[k].values[beyond]:
                ax.axvline(x, color="0.6", lw=4, alpha=0.4)
            ax.plot([], [], color="0.6", lw=4, alpha=0.4, label="worst case > tf (not all converged)")
        ax.axvline(PAPER_VALUES[k], color="r", ls=":", label="paper")
        if best["found"]:
            ax.plot(best["params"][k], best["hitting_time_max"], "wX", mec="k", ms=11, label="best")
        _log_axes(ax, ds, k)
        ax.set_xlabel(_axis_label(k))
        ax.set_ylabel("worst-case hitting time [s]")
        ax.set_title(_title(ds, {k}), fontsize=9)
        ax.legend(fontsize=7)
        yield f"landscape_{k}", fig
        return
    for i, a in enumerate(varying):
        for b in varying[i + 1 :]:
            if only not in (None, (a, b)):
                continue
            yield f"landscape_{a}_{b}", _heatmap(ds, worst, varying, a, b, best)


def _marks(ax, ds, a, b, best, here: bool) -> None:
    """The paper's point, the best point where it is in this panel, and the axes' log ticks."""
    ax.plot(PAPER_VALUES[a], PAPER_VALUES[b], "r*", ms=10, label="paper")
    if here:
        ax.plot(
            best["params"][a], best["params"][b], "wX", mec="k", ms=11,
            label=f"best, {best['hitting_time_max']:.1f} s",
        )  # fmt: skip
        ax.legend(loc="upper right", fontsize=7)
    _log_axes(ax, ds, a, b)


def _heatmap(ds, worst, varying, a, b, best):
    import matplotlib.pyplot as plt

    rest = [k for k in varying if k not in (a, b)]
    vals = worst.where(np.isfinite(worst)).isel({k: 0 for k in GRID_KEYS if k not in varying})
    facets = dict(zip(("col", "row"), rest))
    label = "worst-case hitting time [s] (blank: > tf, not all converged)"
    scale = {"xscale": "log" if is_log(ds[a].values) else "linear"}
    scale["yscale"] = "log" if is_log(ds[b].values) else "linear"
    grid = None  # the facet grid, where there are facets (rest)
    if not rest:
        fig, ax = plt.subplots(figsize=(6, 5))
        im = ax.pcolormesh(
            cell_edges(ds[a].values, scale["xscale"] == "log"),
            cell_edges(ds[b].values, scale["yscale"] == "log"),
            vals.transpose(b, a).values,
            shading="flat",
        )
        fig.colorbar(im, ax=ax, label=label)
        axes = {(): ax}
    else:
        # xarray infers the cell edges in the scale it is given (geometric midpoints on a log
        # axis), as cell_edges does
        grid = vals.plot.pcolormesh(
            x=a,
            y=b,
            **facets,
            **scale,
            shading="auto",
            cbar_kwargs={"label": label},
            figsize=(4 + 3 * ds.sizes[rest[0]], 1 + 3 * (ds.sizes[rest[1]] if len(rest) > 1 else 1)),
        )
        fig = grid.fig
        axes = {}
        for (r, c), ax in np.ndenumerate(grid.axs):
            key = tuple(float(ds[k].values[j]) for k, j in zip(rest, (c, r) if len(rest) > 1 else (c,)))
            axes[key] = ax
    for key, ax in axes.items():
        _marks(ax, ds, a, b, best, best["found"] and all(best["params"][k] == v for k, v in zip(rest, key)))
    if not rest:
        axes[()].legend(loc="upper right", fontsize=8)
        axes[()].set_xlabel(_axis_label(a))
        axes[()].set_ylabel(_axis_label(b))
        axes[()].set_title(_title(ds, set(varying)), fontsize=9)
    else:  # labels on the outer panels only, the title above the facet titles
        assert grid is not None  # made above where there is a rest
        grid.set_xlabels(_axis_label(a))
        grid.set_ylabels(_axis_label(b))
        fig.suptitle(_title(ds, set(varying)), fontsize=10, y=1.02)
    return fig


def draw_landscape(ds, out_dir: str, best: dict, interval: tuple[float, float], formats=("png",)) -> list:
    """The figures of rsjax.plot_landscape (rsjax._sweep._figures, which finds ``best``, a
    best_point dict, and gives ``interval``, the (quantile, confidence) of the dataset's q90
    interval), written into ``out_dir``; returns the paths."""
    import matplotlib.pyplot as plt

    check_formats(formats)
    os.makedirs(out_dir, exist_ok=True)
    paths = []
    for name, fig in landscape_figures(ds, best, interval):
        _save(fig, out_dir, name, formats, paths)
        plt.close(fig)
    return paths
