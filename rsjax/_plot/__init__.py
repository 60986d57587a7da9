"""Figures: of a Solution (the paper's Figures 1-3), of a landscape, of a settle surface, of Floquet
multipliers and of a tuning path. They draw results they are given and import nothing above the
kernels (the results' plot methods call down into them; rsjax paper, in rsjax.cli, runs Section IV).
Matplotlib is imported only when a figure is drawn."""

from ._landscape import draw_landscape
from ._solution import plot_solution

__all__ = ["draw_landscape", "plot_solution"]
