# pyright: basic
"""settle_surface(): T(eps, r) of Theorem 2 from below over a grid of eps and r, beside the local
Floquet prediction."""

from __future__ import annotations

import dataclasses

import numpy as np

from . import _checks
from ._ics import MEASURE
from ._options import TF
from ._params import Params
from ._params import params as make_params
from ._precision import scoped
from ._settle import MEASURES, _renamed, settle
from ._simulate import Options


@scoped  # float64 inside, whatever the caller's JAX (rsjax._precision)
def settle_surface(
    eps_values,
    r_values,
    *,
    count: int = 512,
    seed: int = 0,
    params: Params | None = None,
    tf: float = TF,
    dt: float | None = None,
    tol: float | None = None,
    measure: str = MEASURE,
    verify: bool = False,
    options: Options | None = None,
    progress: bool = False,
    **renamed,
) -> SettleSurface:
    """T(eps, r) lower bounds over grids of eps and r, with the local Floquet prediction
    T ~ period * ln(r / eps) / ln(1 / rho) beside them; ``near_miss`` counts, per (eps, r), the
    samples whose hitting time is a near miss. dt or tol, measure, verify and options as in settle
    (verify is off by default here: one LSODA solve per point); ``exceedance`` holds, per point, the
    exceedance bound of its T_estimate and ``worst_verified`` (None where not verified); ``count``
    draws per point (``samples=`` is accepted as its former spelling); ``progress``: a tqdm bar over
    the (eps, r) points on stderr."""
    from ._floquet import floquet

    _, count = _renamed(renamed, None, count)
    count = _checks.integer("count", count)
    _checks.step(dt, tol)
    _checks.choice("measure", measure, MEASURES)
    # every input checked before the Floquet rates are computed
    eps_values = _checks.positive("eps_values", eps_values).reshape(-1)
    r_values = _checks.positive("r_values", r_values).reshape(-1)
    p = params or make_params()
    rho = float(np.asarray(floquet(p).spectral_radius))
    T_period = float(np.asarray(p.T))
    est = np.full((eps_values.size, r_values.size), np.nan)
    near = np.zeros((eps_values.size, r_values.size), np.int64)
    exceed = np.full((eps_values.size, r_values.size), np.nan)
    beyond = np.zeros((eps_values.size, r_values.size))
    verified = np.full((eps_values.size, r_values.size), None, dtype=object)
    from tqdm import tqdm

    points = [(i, e, j, r) for i, e in enumerate(eps_values) for j, r in enumerate(r_values)]
    for i, e, j, r in tqdm(
        points, desc="settle_surface", unit="point", disable=not _checks.boolean("progress", progress)
    ):
        s = settle(
            e,
            r,
            count=count,
            seed=seed,
            params=p,
            tf=tf,
            dt=dt,
            tol=tol,
            measure=measure,
            verify=verify,
            options=options,
        )
        est[i, j] = np.nan if s.T_estimate is None else s.T_estimate
        near[i, j] = s.near_miss
        beyond[i, j] = s.beyond_tf
        exceed[i, j] = np.nan if s.exceedance is None else s.exceedance["probability"]
        verified[i, j] = s.worst_verified
    pred = T_period * np.log(r_values[None, :] / eps_values[:, None]) / np.log(1.0 / rho)
    return SettleSurface(
        eps=eps_values,
        r=r_values,
        T_estimate=est,
        floquet_prediction=pred,
        spectral_radius=rho,
        near_miss=near,
        exceedance=exceed,
        worst_verified=verified,
        samples=int(count),
        measure=measure,
        beyond_tf=beyond,
        tf=float(tf),
    )


@dataclasses.dataclass(frozen=True, eq=False)
class SettleSurface:
    """T(eps, r) from below over a grid (rsjax.settle_surface): arrays of shape (len eps, len r).

    T_estimate: the largest hitting time found per point (NaN where none converged), a lower
    bound; floquet_prediction: T ln(r / eps) / ln(1 / rho), the local prediction; near_miss: the
    samples flagged near miss; exceedance: T_estimate's exceedance bound; worst_verified: whether
    LSODA agrees with the worst case (None where not verified); beyond_tf: the share of the draws
    not converged by tf (where above 0, T(eps, r) > tf, and T_estimate is only the slowest of those
    that converged: no worst case); tf: the horizon."""

    eps: np.ndarray
    r: np.ndarray
    T_estimate: np.ndarray
    floquet_prediction: np.ndarray
    spectral_radius: float
    near_miss: np.ndarray
    exceedance: np.ndarray
    worst_verified: np.ndarray
    samples: int
    measure: str
    beyond_tf: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 0)))
    tf: float = TF

    def __post_init__(self):
        if self.beyond_tf.shape != self.T_estimate.shape:  # made without it: none known beyond tf
            object.__setattr__(self, "beyond_tf", np.zeros(self.T_estimate.shape))

    def to_dict(self) -> dict:
        """JSON-ready: lists, null where there is no number."""
        fin = lambda a: [[float(x) if np.isfinite(x) else None for x in row] for row in a]
        return {
            "eps": self.eps.tolist(),
            "r": self.r.tolist(),
            "T_estimate": fin(self.T_estimate),
            "floquet_prediction": fin(self.floquet_prediction),
            "spectral_radius": self.spectral_radius,
            "near_miss": self.near_miss.tolist(),
            "exceedance": fin(self.exceedance),
            "worst_verified": self.worst_verified.tolist(),
            "samples": self.samples,
            "measure": self.measure,
            "beyond_tf": self.beyond_tf.tolist(),
            "tf": self.tf,
        }

    def to_xarray(self):
        """A CF-conventional Dataset over the dims (eps, r)."""
        import xarray as xr

        from ._cf import annotate

        dims = ("eps", "r")
        ds = xr.Dataset(
            {
                "T_estimate": (dims, self.T_estimate),
                "floquet_prediction": (dims, self.floquet_prediction),
                "near_miss_count": (dims, self.near_miss),
                "exceedance": (dims, self.exceedance),
            },
            coords={"eps": self.eps, "r": self.r},
        )
        ds.attrs.update(spectral_radius=self.spectral_radius, samples=self.samples, measure=self.measure)
        return annotate(ds, title="rsjax.settle_surface: T(eps, r) of Theorem 2 from below")

    def summary(self):
        """to_dict() as a dict that prints as ``rsjax settle --surface-eps ...``'s text, one line
        per (eps, r) (rsjax.Summary)."""
        from ._summary import Summary, surface_lines

        return Summary(self.to_dict(), surface_lines(self))

    def _head(self) -> str:
        return (
            f"{self.eps.size} eps x {self.r.size} r, {self.samples} draws per point ({self.measure}); "
            f"Floquet rho {self.spectral_radius:.6f}"
        )

    def __repr__(self) -> str:
        from ._summary import short_repr, surface_lines

        return short_repr("SettleSurface", self._head(), surface_lines(self))

    def _repr_html_(self) -> str:
        from ._summary import html_repr, surface_lines

        return html_repr("SettleSurface", self._head(), surface_lines(self))

    def plot(self, ax=None):
        """T(eps, r) lower bounds against r, one line per eps, with the Floquet prediction dashed;
        on ``ax`` where given, else on a new figure. Returns the matplotlib Figure."""
        from ._plot._settle import plot_surface

        return plot_surface(self, ax)
