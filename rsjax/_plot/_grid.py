"""Cell edges of a grid plot in the axis's own scale: a heatmap cell is centred on its grid value
as the reader sees the axis, so on a log axis its edges are the geometric midpoints between
neighbouring values (and the ends mirrored in log space), on a linear axis the arithmetic ones."""

from __future__ import annotations

import numpy as np

# two positive values this far apart or more are drawn on a log scale
LOG_RATIO = 10.0
SINGLE = 1.2  # a one-value axis: a cell from v / 1.2 to v * 1.2 (log), v -/+ 0.2 |v| (linear)


def _spread(d) -> float:
    """How unequal the steps ``d`` are: their spread over their mean size."""
    return float(np.ptp(d) / np.mean(np.abs(d)))


def is_log(values) -> bool:
    """Whether an axis of these sorted grid values is drawn on a log scale: all positive, and,
    for three values or more, more evenly spaced in log than in linear terms (a geomspace grid,
    [1, 3, 9]); for two, the larger at least LOG_RATIO times the smaller."""
    v = np.asarray(values, float).reshape(-1)
    if v.size < 2 or not np.all(v > 0) or v.max() == v.min():
        return False
    if v.size == 2:
        return bool(v.max() / v.min() >= LOG_RATIO)
    return _spread(np.diff(np.log(v))) < _spread(np.diff(v)) - 1e-9


def cell_edges(values, log: bool | None = None) -> np.ndarray:
    """The len(values) + 1 edges of the cells centred on sorted grid ``values``, in the scale the
    axis is drawn in (``log`` None: is_log(values)): geometric midpoints on a log axis,
    arithmetic ones on a linear axis, the outer edges mirrored about the end values."""
    v = np.asarray(values, float).reshape(-1)
    if log is None:
        log = is_log(v)
    if log and not np.all(v > 0):
        raise ValueError("cell_edges: a log axis needs positive values")
    w = np.log(v) if log else v
    if w.size == 1:
        half = np.log(SINGLE) if log else (abs(w[0]) * (SINGLE - 1) or 0.5)
        e = np.array([w[0] - half, w[0] + half])
    else:
        mid = (w[1:] + w[:-1]) / 2
        e = np.concatenate([[2 * w[0] - mid[0]], mid, [2 * w[-1] - mid[-1]]])
    return np.exp(e) if log else e
