"""The explorer's landscape context: the worst-case hitting time over a (k_u, k_v) grid at one
(M, T), from a landscape the user names (an rsjax.Landscape, an xarray Dataset of one, or the path
of a sweep's output) or computed once at low resolution with rsjax.landscape."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from .._landscape import Landscape, landscape
from .._precision import scoped
from ._settings import SLIDERS, Settings


@dataclasses.dataclass(frozen=True)
class Heatmap:
    """worst[i, j]: the largest hitting time at (k_u[i], k_v[j]) (inf where some initial condition
    did not converge by tf); best: the grid's smallest worst case, (k_u, k_v), or None; at: the
    (M, T, eps, radius) it was computed at; title: where it came from."""

    k_u: np.ndarray
    k_v: np.ndarray
    worst: np.ndarray
    best: tuple | None
    at: tuple
    title: str

    def differs(self, s: Settings) -> bool:
        """Whether ``s`` is at another (M, T, eps, radius) than the heatmap."""
        return not np.allclose((s.M, s.T, s.eps, s.radius), self.at, rtol=1e-9, atol=0.0)


def from_landscape(source, s: Settings) -> Heatmap:
    """The (k_u, k_v) plane of a landscape at the grid's (M, T) nearest to ``s``'s. ``source``: an
    rsjax.Landscape, an xarray Dataset rsjax.run_sweep wrote, or the path of one (.nc or .zarr)."""
    if isinstance(source, Landscape):
        ds = source.dataset
    elif isinstance(source, (str, bytes)) or hasattr(source, "__fspath__"):
        from .._sweep import open_dataset

        ds = open_dataset(str(source))
    else:
        ds = source
    if "hitting_time_max" not in getattr(ds, "data_vars", {}):
        raise ValueError("landscape: not a landscape Dataset (it has no hitting_time_max)")
    for k in ("k_u", "k_v"):
        if ds.sizes.get(k, 0) < 2:
            raise ValueError(
                f"landscape: its grid has {ds.sizes.get(k, 0)} value(s) of {k}; a heatmap needs 2 or more"
            )
    plane = ds.sel(M=s.M, T=s.T, method="nearest")
    worst = np.asarray(plane["hitting_time_max"].transpose("k_u", "k_v").values, float)
    k_u, k_v = np.asarray(ds["k_u"].values, float), np.asarray(ds["k_v"].values, float)
    M, T = float(plane["M"]), float(plane["T"])
    cfg = _config(ds)
    eps = float(cfg.get("run", {}).get("eps", s.eps))
    radius = float(cfg.get("initial_conditions", {}).get("radius", s.radius))
    return Heatmap(
        k_u, k_v, worst, _best(k_u, k_v, worst), (M, T, eps, radius), f"landscape at M={M:g}, T={T:g}"
    )


def _config(ds) -> dict:
    import json

    return json.loads(ds.attrs["config"]) if "config" in ds.attrs else {}


def _best(k_u, k_v, worst):
    if not np.isfinite(worst).any():
        return None
    i, j = np.unravel_index(np.argmin(np.where(np.isfinite(worst), worst, np.inf)), worst.shape)
    return float(k_u[i]), float(k_v[j])


@scoped  # on the explorer's worker thread: float64 there too (rsjax._precision)
def compute(s: Settings, num: int = 6, count: int = 32) -> Heatmap:
    """A num x num log grid over the sliders' (k_u, k_v) ranges at ``s``'s M, T, eps and radius,
    ``count`` initial conditions each (seed and measure as ``s``), by rsjax.landscape."""
    grid: dict[str, Any] = {
        k: {"start": SLIDERS[k].lo, "stop": SLIDERS[k].hi, "num": num, "log": True} for k in ("k_u", "k_v")
    }
    land = landscape(
        **grid,
        M=s.M,
        T=s.T,
        count=count,
        radius=s.radius,
        seed=s.seed,
        measure=s.measure,
        eps=s.eps,
        tf=s.tf,
        dt=s.dt,
        floquet=False,
    )
    h = from_landscape(land, s)
    title = (
        f"worst of {count} ICs on a {num}x{num} grid at M={s.M:g}, T={s.T:g}, eps={s.eps:g}, r={s.radius:g}"
    )
    return dataclasses.replace(h, at=(s.M, s.T, s.eps, s.radius), title=title)
