"""The interactive explorer (rsjax.explore): ipywidgets over one point of the gains, in Jupyter and
Voilà. Settings and their code (_settings), the answer for a point (_answer), the landscape context
(_heatmap), the widgets and their drawing (_view), the HTML of the page's parts (_page), the moves
served newest first (_worker), the kernels built after the first answer (_warmup), the fixed tour
of the ranges (_tour) and the Explorer that ties them together (_app); the figures are
rsjax._plot._explore."""

from ._app import Explorer, explore
from ._settings import Settings

__all__ = ["Explorer", "Settings", "explore"]
