"""Figures of a landscape: the best point found here, drawn by rsjax._plot (which imports nothing
from the sweep)."""

from __future__ import annotations

from .._plot._landscape import draw_landscape
from ._dataset import CONFIDENCE, QUANTILE, best_point


def plot_landscape(ds, out_dir: str, peak_control_bound: float | None = None, formats=("png",)) -> list:
    """Figures of hitting_time_max over the grid, every grid point shown. One varying axis: a line
    plot with each point's q90 interval. Two: a heatmap. Three or four: for each pair of axes, a
    grid of heatmaps (xarray facets, ``col=`` and ``row=``) over the other varying axes. The
    paper's point is marked where it lies in the range, the best point (best_point under
    ``peak_control_bound``) in the panel that holds it; titles give eps, tf, the number of initial
    conditions and the values held fixed. Each figure is written once per format (png, pdf, svg)."""
    return draw_landscape(ds, out_dir, best_point(ds, peak_control_bound), (QUANTILE, CONFIDENCE), formats)
