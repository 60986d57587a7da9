"""Figures of a landscape Dataset (rsjax.run_sweep)."""

from __future__ import annotations

import json
import os

import numpy as np

from .._params import PAPER_VALUES
from .._sweep._config import GRID_KEYS
from .._sweep._dataset import CONFIDENCE, QUANTILE, best_point

def _title(ds, shown) -> str:
    """eps, tf, the number of initial conditions and the grid values held fixed in a plot."""
    run = json.loads(ds.attrs["config"])["run"] if "config" in ds.attrs else {}
    fixed = ", ".join(f"{k}={float(ds[k].values[0]):g}" for k in GRID_KEYS if k not in shown)
    return (f"eps={run.get('eps', float('nan')):g}, tf={run.get('tf', float('nan')):g} s, "
            f"{ds.sizes['ic']} ICs" + (f", {fixed}" if fixed else ""))


def plot_landscape(ds, out_dir: str, peak_control_bound: float | None = None) -> list:
    """Heatmaps of hitting_time_max over each 2-D slice with two varying axes, line plots for one
    varying axis; the paper's point is marked where it lies in the grid's range, and the best point
    (best_point under ``peak_control_bound``) where it lies in the slice. Titles give eps, tf, the
    number of initial conditions and the grid values held fixed; the line plot also draws each
    point's q90 order-statistic interval."""
    import matplotlib.pyplot as plt

    varying = [k for k in GRID_KEYS if ds.sizes[k] > 1]
    os.makedirs(out_dir, exist_ok=True)
    paths = []
    worst = ds["hitting_time_max"]
    best = best_point(ds, peak_control_bound)
    if len(varying) == 1:
        k = varying[0]
        fig, ax = plt.subplots(figsize=(6, 4))
        ax.plot(ds[k], worst.squeeze(), "o-", label="worst case (max over ICs)")
        if "hitting_time_q90" in ds:
            q = ds["hitting_time_q90"].squeeze().values
            lo = ds["hitting_time_q90_low"].squeeze().values
            hi = ds["hitting_time_q90_high"].squeeze().values
            hi = np.where(np.isfinite(hi), hi, q)      # an unbounded end is not drawn
            ok = np.isfinite(q)
            ax.errorbar(ds[k].values[ok], q[ok], yerr=[q[ok] - lo[ok], np.maximum(hi[ok] - q[ok], 0)],
                        fmt="s", ms=3, color="gray", capsize=2, label=f"q{QUANTILE:g}, {CONFIDENCE:.0%} interval")
        ax.axvline(PAPER_VALUES[k], color="r", ls=":", label="paper")
        if best["found"]:
            ax.plot(best["params"][k], best["hitting_time_max"], "wX", mec="k", ms=11, label="best")
        ax.set_xlabel(k)
        ax.set_ylabel("worst-case hitting time [s]")
        ax.set_title(_title(ds, {k}), fontsize=9)
        ax.legend(fontsize=7)
        paths.append(os.path.join(out_dir, f"landscape_{k}.png"))
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)
    for i, a in enumerate(varying):
        for b in varying[i + 1:]:
            others = {k: 0 for k in varying if k not in (a, b)}
            sl = worst.isel(others).squeeze()
            sl = sl.transpose(b, a) if sl.dims[0] != b else sl
            fig, ax = plt.subplots(figsize=(6, 5))
            vals = np.where(np.isfinite(sl.values), sl.values, np.nan)
            im = ax.pcolormesh(ds[a], ds[b], vals, shading="auto")
            fig.colorbar(im, ax=ax, label="worst-case hitting time [s] (blank: not all converged)")
            ax.plot(PAPER_VALUES[a], PAPER_VALUES[b], "r*", ms=12, label="paper")
            in_slice = best["found"] and all(
                best["params"][k] == float(ds[k].values[0]) for k in others)
            if in_slice:
                ax.plot(best["params"][a], best["params"][b], "wX", mec="k", ms=12,
                        label=f"best, {best['hitting_time_max']:.1f} s")
            for name, setter in ((a, ax.set_xscale), (b, ax.set_yscale)):
                v = ds[name].values
                if v.max() / v.min() >= 10:    # a log-spaced axis reads better on a log scale
                    setter("log")
            ax.set_xlabel(a)
            ax.set_ylabel(b)
            ax.set_title(_title(ds, {a, b}) + (f"\nfixed at index 0: {', '.join(others)}" if others else ""),
                         fontsize=9)
            ax.legend(loc="upper right", fontsize=8)
            paths.append(os.path.join(out_dir, f"landscape_{a}_{b}.png"))
            fig.savefig(paths[-1], dpi=110)
            plt.close(fig)
    return paths
