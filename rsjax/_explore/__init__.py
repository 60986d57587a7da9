"""The interactive explorer (rsjax.explore): ipywidgets over one point of the gains, in Jupyter and
Voilà. Settings and their code (_settings), the answer for a point (_answer), the landscape context
(_heatmap) and the widgets (_app); the figures are rsjax._plot._explore."""

from ._app import Explorer, explore
from ._settings import Settings

__all__ = ["Explorer", "Settings", "explore"]
