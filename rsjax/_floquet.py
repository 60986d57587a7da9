"""Floquet analysis of Theorem 1's local exponential stability: the monodromy matrix of the closed-loop
error system linearised at x~ = 0 over one period, its eigenvalues (the Floquet multipliers), the
spectral radius rho and the e-folding time T / ln(1/rho).

The linearisation is x~' = A(t) x~ with A(t) the Jacobian of the closed loop (1) + (13)-(14) at the
virtual trajectory (x_r, y_r, 0, 0, 0). It is stiff where k_v x_r^4 is large (large M T, large gains),
so the monodromy is built with the fourth-order Magnus integrator, whose steps are matrix
exponentials: exact for constant A and stable however stiff A is.
"""

from __future__ import annotations

import dataclasses
import logging
import math

import jax
import jax.numpy as jnp
import numpy as np

from . import _checks
from ._laws import closed_loop
from ._model import State
from ._params import Params
from ._precision import scoped
from ._reference import PAPER, Reference, reference_values

log = logging.getLogger("rsjax")


@dataclasses.dataclass(frozen=True, eq=False)
class Floquet:
    """Floquet data of the linearised error system (rsjax.floquet); every field has the parameters'
    broadcast batch shape B in front.

    monodromy (*B, 5, 5): Phi(T); multipliers (*B, 5): its eigenvalues, complex, by decreasing
    modulus; spectral_radius (*B): rho, the largest modulus (Theorem 1's local rate: an error
    shrinks by rho per period); efold_time (*B): T / ln(1/rho), the time for a small error to
    shrink by e (+inf where rho >= 1: no local decay; NaN where rho did not settle, strict=False);
    steps (*B): steps per period at which rho settled; params: the parameters, broadcast to B.
    """

    monodromy: np.ndarray
    multipliers: np.ndarray
    spectral_radius: np.ndarray
    efold_time: np.ndarray
    steps: np.ndarray
    params: dict

    @property
    def shape(self) -> tuple:
        return self.spectral_radius.shape

    def to_dict(self) -> dict:
        """JSON-ready nested lists (multipliers as [real, imag] pairs; null for NaN, and for the
        infinite e-folding time of rho >= 1) and the parameters."""
        fin = np.vectorize(lambda v: float(v) if np.isfinite(v) else None, otypes=[object])
        mult = np.stack([np.real(self.multipliers), np.imag(self.multipliers)], axis=-1)
        params = {k: np.asarray(v).tolist() for k, v in self.params.items()}
        eps = np.asarray(self.params.get("eps", np.nan))
        if eps.size and np.all(eps == eps.reshape(-1)[0]):
            params["eps"] = float(eps.reshape(-1)[0])  # one number: the linearisation does not use it
        return {
            "shape": list(self.shape),
            "params": params,
            "spectral_radius": fin(self.spectral_radius).tolist(),
            "efold_time": fin(self.efold_time).tolist(),
            "multipliers": mult.tolist(),
            "steps_per_period": np.asarray(self.steps).tolist(),
        }

    def to_xarray(self, dims: tuple | None = None):
        """A CF-conventional Dataset; a grid (meshgrid of values) gets the dims k_u, k_v, M, T as
        they vary."""
        import xarray as xr

        from ._cf import annotate, batch_coords

        d, coords = batch_coords(self.shape, self.params, None, 0, dims)
        ds = xr.Dataset(
            {
                "spectral_radius": (d, self.spectral_radius),
                "efold_time": (d, self.efold_time),
                "multipliers_real": (d + ("multiplier",), np.real(self.multipliers)),
                "multipliers_imag": (d + ("multiplier",), np.imag(self.multipliers)),
                "monodromy": (d + ("row", "col"), self.monodromy),
                "steps": (d, np.asarray(self.steps)),
            },
            coords={**coords, "multiplier": np.arange(5)},
        )
        return annotate(ds, title="rsjax.floquet: Floquet multipliers of the linearised error system")

    def summary(self):
        """to_dict() as a dict that prints as ``rsjax floquet``'s text, one line per setting: its
        parameters, rho and the e-folding time (rsjax.Summary)."""
        from ._summary import Summary, floquet_lines

        return Summary(self.to_dict(), floquet_lines(self))

    def _head(self) -> str:
        n = self.spectral_radius.size
        return f"shape {self.shape}, {n} setting{'s' if n != 1 else ''}"

    def __repr__(self) -> str:
        from ._summary import floquet_lines, short_repr

        return short_repr("Floquet", self._head(), floquet_lines(self))

    def _repr_html_(self) -> str:
        from ._summary import floquet_lines, html_repr

        return html_repr("Floquet", self._head(), floquet_lines(self))

    def plot(self, ax=None):
        """The multipliers in the complex plane with the unit circle (all of them, for every setting)."""
        from ._plot._floquet import plot_multipliers

        return plot_multipliers(self, ax)


def jacobian(t, p: Params, reference: Reference = PAPER):
    """A(t): the Jacobian of the tracking closed loop at the virtual trajectory, for one setting."""
    ref = reference_values(reference, t, p.M, p.T)
    base = jnp.stack([ref.x_r, ref.y_r, 0.0 * ref.x_r, 0.0 * ref.x_r, 0.0 * ref.x_r])

    def f(v):
        return jnp.stack(list(closed_loop(t, State(*v), p, reference, switch=False)))

    return jax.jacfwd(f)(base)


def _stiffness_along_reference(t, p: Params, reference: Reference):
    ref = reference_values(reference, t, p.M, p.T)
    x2, y2 = ref.x_r**2, ref.y_r**2
    return p.k_u + p.k_v * (1.0 + x2 * (1.0 + x2 + y2)) + jnp.abs(ref.v_r) * (1.0 + jnp.abs(ref.x_r))


def _grid(p: Params, reference: Reference, steps: int, fine: int = 4096):
    """Step boundaries on one period, denser where A(t) is stiff: half the steps follow the local
    gain (equidistributing h * |A|), half are spread evenly; T/2 is always a boundary."""
    halves = []
    for a, b in ((0.0, 0.5), (0.5, 1.0)):
        s = a + (b - a) * (jnp.arange(fine) + 0.5) / fine
        lam = _stiffness_along_reference(s * p.T, p, reference)
        dens = lam / jnp.mean(lam) + 1.0
        cum = jnp.concatenate([jnp.zeros(1), jnp.cumsum(dens)])
        cum = cum / cum[-1]
        edges = a + (b - a) * jnp.arange(fine + 1) / fine
        q = jnp.arange(steps // 2 + 1) / (steps // 2)
        halves.append(jnp.interp(q, cum, edges))
    return jnp.concatenate([halves[0][:-1], halves[1]]) * p.T


def monodromy(p: Params, reference: Reference = PAPER, steps: int = 2048):
    """Phi(T) of x~' = A(t) x~ for one parameter setting, by Magnus-4 on ``steps`` steps per period
    placed by _grid."""
    ts = _grid(p, reference, steps)
    g = 0.5 / math.sqrt(3.0)
    c1, c2 = 0.5 - g, 0.5 + g

    def body(i, phi):
        t0, h = ts[i], ts[i + 1] - ts[i]
        a1, a2 = jacobian(t0 + c1 * h, p, reference), jacobian(t0 + c2 * h, p, reference)
        omega = 0.5 * h * (a1 + a2) + (math.sqrt(3.0) / 12.0) * h * h * (a2 @ a1 - a1 @ a2)
        return jax.scipy.linalg.expm(omega) @ phi

    return jax.lax.fori_loop(0, steps, body, jnp.eye(5, dtype=jnp.result_type(p.T)))


_batched = jax.jit(jax.vmap(monodromy, in_axes=(0, None, None)), static_argnums=(1, 2))


def _radius(mono):
    return np.abs(np.linalg.eigvals(mono)).max(axis=-1)


def _refine(mono, flat: Params, reference, steps: int, rtol: float, max_steps: int, strict: bool):
    """Double the steps per period of the settings whose rho still moves by more than rtol, up to
    max_steps; returns the monodromies, the steps each used and which never settled (strict:
    ValueError naming the first instead)."""
    n = flat.T.size
    used = np.full(n, steps)
    todo = np.arange(n)
    unsettled = np.zeros(n, bool)
    log.info("floquet: %d setting%s, %d steps per period", n, "s" if n != 1 else "", steps)
    while todo.size:
        steps *= 2
        log.info("floquet: %d not settled to rtol %g yet; %d steps per period", todo.size, rtol, steps)
        if steps > max_steps:
            if strict:
                bad = {k: float(v[todo[0]]) for k, v in flat._asdict().items()}
                raise ValueError(
                    f"steps: the monodromy did not settle to rtol={rtol:g} within "
                    f"{max_steps} steps per period at {bad}"
                )
            unsettled[todo] = True
            break
        # subsets padded to a power of two: a handful of sizes compile, not one per count
        size = 1 << max(0, (todo.size - 1).bit_length())
        idx = np.concatenate([todo, np.repeat(todo[:1], size - todo.size)])
        sub = Params(*(jnp.asarray(a[idx]) for a in flat))
        finer = np.asarray(_batched(sub, reference, steps))[: todo.size]
        r0, r1 = _radius(mono[todo]), _radius(finer)
        mono[todo] = finer
        used[todo] = steps
        todo = todo[np.abs(r1 - r0) > rtol * np.maximum(r1, 1e-300)]
    if unsettled.any():
        log.info(
            "floquet: %d of %d not settled within %d steps per period (NaN)", unsettled.sum(), n, max_steps
        )
    else:
        log.info("floquet: all %d settled to rtol %g, at most %d steps per period", n, rtol, used.max())
    return mono, used, unsettled


@scoped
def floquet(
    params: Params | None = None,
    reference: Reference = PAPER,
    steps: int = 2048,
    rtol: float = 1e-6,
    max_steps: int = 1 << 17,
    strict: bool = True,
) -> Floquet:
    """Floquet multipliers, spectral radius and e-folding time, vectorised over the (broadcast)
    parameter shapes (``params`` default: the paper's values (18), as in gradient, tune and
    settle). eps is not used (the linearisation does not see the switch).

    The steps per period double, for the settings not yet settled, until rho changes by less than
    rtol (relative) between two levels; a setting still unsettled at max_steps raises ValueError
    rather than return an unconverged rate (with strict=False its rho and e-folding time are NaN).
    """
    if params is None:
        from ._params import params as paper_params

        params = paper_params()
    p = _checks.params(params)
    _checks.number_in("rtol", rtol, 0.0, 1.0, lo_open=True)
    _checks.integer("max_steps", max_steps, minimum=16)
    _checks.boolean("strict", strict)
    if not isinstance(steps, int) or steps < 16 or steps % 2:
        raise ValueError(f"steps: must be an even integer >= 16, got {steps!r}")
    if max_steps < 2 * steps:  # settling compares rho at steps with rho at 2 * steps at least
        raise ValueError(
            f"max_steps: must be at least twice steps ({2 * steps}), the first level rho is "
            f"compared at; got {max_steps}"
        )
    shape = np.broadcast_shapes(*(a.shape for a in p))
    flat = Params(*(np.broadcast_to(a, shape).reshape(-1) for a in p))
    mono = np.array(_batched(Params(*map(jnp.asarray, flat)), reference, steps))
    mono, used, unsettled = _refine(mono, flat, reference, steps, rtol, max_steps, strict)
    ev = np.linalg.eigvals(mono)
    ev = np.take_along_axis(ev, np.argsort(-np.abs(ev), axis=-1), axis=-1)
    rho = np.where(unsettled, np.nan, np.abs(ev[..., 0]))
    with np.errstate(divide="ignore"):
        efold = np.where(rho < 1, flat.T / np.log(1.0 / np.where(rho < 1, rho, 0.5)), np.inf)
    efold = np.where(unsettled, np.nan, efold)
    return Floquet(
        mono.reshape(shape + (5, 5)),
        ev.reshape(shape + (5,)),
        rho.reshape(shape),
        efold.reshape(shape),
        used.reshape(shape),
        {k: np.broadcast_to(v, shape).copy() for k, v in p._asdict().items()},
    )
