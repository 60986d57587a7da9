"""Figures: of a Solution (the paper's Figures 1-3), of a landscape, of a settle surface, and the
paper's Section IV reproduced. Matplotlib is imported only when a figure is drawn."""

from ._landscape import plot_landscape
from ._paper import reproduce
from ._solution import plot_solution

__all__ = ["plot_landscape", "plot_solution", "reproduce"]
