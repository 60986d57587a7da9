"""Figures of a landscape Dataset (rsjax.run_sweep)."""

from __future__ import annotations

import json
import os

import numpy as np

from .._params import GAINS as GRID_KEYS
from .._params import PAPER_VALUES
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


def _log_axes(ax, ds, a, b):
    for name, setter in ((a, ax.set_xscale), (b, ax.set_yscale)):
        v = ds[name].values
        if v.max() / v.min() >= 10:  # a log-spaced axis reads better on a log scale
            setter("log")


def _axis_label(k):
    from .._cf import units

    return f"{k} [{units(k)}]"


def draw_landscape(ds, out_dir: str, best: dict, interval: tuple[float, float], formats=("png",)) -> list:
    """The figures of rsjax.plot_landscape (rsjax._sweep._figures, which finds ``best``, a
    best_point dict, and gives ``interval``, the (quantile, confidence) of the dataset's q90
    interval), written into ``out_dir``; returns the paths."""
    import matplotlib.pyplot as plt

    check_formats(formats)
    quantile, confidence = interval
    varying = [k for k in GRID_KEYS if ds.sizes[k] > 1]
    os.makedirs(out_dir, exist_ok=True)
    paths = []
    worst = ds["hitting_time_max"]
    if len(varying) == 1:
        k = varying[0]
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
        ax.axvline(PAPER_VALUES[k], color="r", ls=":", label="paper")
        if best["found"]:
            ax.plot(best["params"][k], best["hitting_time_max"], "wX", mec="k", ms=11, label="best")
        ax.set_xlabel(_axis_label(k))
        ax.set_ylabel("worst-case hitting time [s]")
        ax.set_title(_title(ds, {k}), fontsize=9)
        ax.legend(fontsize=7)
        _save(fig, out_dir, f"landscape_{k}", formats, paths)
        plt.close(fig)
    for i, a in enumerate(varying):
        for b in varying[i + 1 :]:
            rest = [k for k in varying if k not in (a, b)]
            vals = worst.where(np.isfinite(worst)).isel({k: 0 for k in GRID_KEYS if k not in varying})
            facets = dict(zip(("col", "row"), rest))
            label = "worst-case hitting time [s] (blank: not all converged)"
            if not rest:
                fig, ax = plt.subplots(figsize=(6, 5))
                im = ax.pcolormesh(ds[a], ds[b], vals.transpose(b, a).values, shading="auto")
                fig.colorbar(im, ax=ax, label=label)
                axes = {(): ax}
            else:
                grid = vals.plot.pcolormesh(
                    x=a,
                    y=b,
                    **facets,
                    shading="auto",
                    cbar_kwargs={"label": label},
                    figsize=(4 + 3 * ds.sizes[rest[0]], 1 + 3 * (ds.sizes[rest[1]] if len(rest) > 1 else 1)),
                )
                fig = grid.fig
                axes = {}
                for (r, c), ax in np.ndenumerate(grid.axs):
                    key = tuple(
                        float(ds[k].values[j]) for k, j in zip(rest, (c, r) if len(rest) > 1 else (c,))
                    )
                    axes[key] = ax
            for key, ax in axes.items():
                ax.plot(PAPER_VALUES[a], PAPER_VALUES[b], "r*", ms=10, label="paper")
                here = best["found"] and all(best["params"][k] == v for k, v in zip(rest, key))
                if here:
                    ax.plot(
                        best["params"][a],
                        best["params"][b],
                        "wX",
                        mec="k",
                        ms=11,
                        label=f"best, {best['hitting_time_max']:.1f} s",
                    )
                    ax.legend(loc="upper right", fontsize=7)
                _log_axes(ax, ds, a, b)
            if not rest:
                axes[()].legend(loc="upper right", fontsize=8)
                axes[()].set_xlabel(_axis_label(a))
                axes[()].set_ylabel(_axis_label(b))
                axes[()].set_title(_title(ds, set(varying)), fontsize=9)
            else:  # labels on the outer panels only, the title above the facet titles
                grid.set_xlabels(_axis_label(a))
                grid.set_ylabels(_axis_label(b))
                fig.suptitle(_title(ds, set(varying)), fontsize=10, y=1.02)
            _save(fig, out_dir, f"landscape_{a}_{b}", formats, paths)
            plt.close(fig)
    return paths
