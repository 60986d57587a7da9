"""CF-conventional datasets: one vocabulary of units and long names for every variable rsjax writes,
the status as CF flags, named dims for product grids, and the global attributes (Conventions,
title, history, source, config). Shared by Solution.to_xarray, the sweep landscape, Settle,
SettleSurface and Floquet, so that a variable means the same, with the same units, everywhere.

Units are UDUNITS strings. The sphere has unit radius, so the contact point (x, y) is in sphere
radii ("1"), the controls u, v are angular velocities ("rad s-1") and the gains k_u, k_v rates
("s-1").
"""

from __future__ import annotations

import datetime
import json
import sys

import numpy as np

from ._status import FINAL, Status
from ._version import __version__

CONVENTIONS = "CF-1.10"
PARAMS = ("k_u", "k_v", "M", "T", "eps")

# name: (units, long_name); a variable named NAME_low / NAME_high / NAME_q90 takes NAME's units
VOCABULARY = {
    # parameters and coordinates
    "k_u": ("s-1", "tracking gain k_u of (13)"),
    "k_v": ("s-1", "tracking gain k_v of (14)"),
    "M": ("rad s-1", "amplitude M of the virtual controls u_r, v_r (5)-(8)"),
    "T": ("s", "period T of the virtual trajectory (5)-(8)"),
    "eps": ("1", "radius eps of the ball where the regulator (16)-(17) switches off"),
    "ic": ("1", "initial condition index"),
    "state": ("1", "state component (x, y, z1, z2, z3) of (1)"),
    "period": ("1", "period index k of the period boundary t = kT"),
    "r": ("1", "radius r of the initial-condition set |x^(0)| <= r"),
    "time": ("s", "time"),
    "multiplier": ("1", "Floquet multiplier index, by decreasing modulus"),
    "row": ("1", "monodromy matrix row"),
    "col": ("1", "monodromy matrix column"),
    # per trajectory
    "status": ("1", "how the trajectory ended"),
    "hitting_time": ("s", "first time with |x^| < eps (Theorem 2)"),
    "initial_state": ("1", "initial state x^(0)"),
    "final_state": ("1", "state where the trajectory stops"),
    "max_norm": ("1", "largest |x^| over the run"),
    "peak_u": ("rad s-1", "largest |u| over the run"),
    "peak_v": ("rad s-1", "largest |v| over the run"),
    "peak_control": ("rad s-1", "largest max(|u|, |v|) over the run"),
    "effort": ("rad2 s-1", "control effort, the integral of u^2 + v^2"),
    "period_norms": ("1", "|x^(kT)| at the period boundaries"),
    "near_miss": ("1", "the hitting time is ill-conditioned (a near miss)"),
    "entry_margin": ("1", "1 - min|x^|/eps over the dip that entered the ball"),
    "prior_margin": ("1", "min|x^|/eps - 1 over the earlier approaches to the ball"),
    "horizon": ("s", "the horizon the trajectory was run to"),
    "trajectory": ("1", "stored coarse trajectory"),
    "times": ("s", "times of the stored trajectory"),
    # per grid point (sweeps)
    "hitting_time_max": ("s", "worst-case hitting time over the initial conditions"),
    "hitting_time_max_converged": ("s", "largest hitting time over the converged initial conditions"),
    "hitting_time_max_exceedance": ("1", "exceedance bound of hitting_time_max_converged"),
    "hitting_time_q90": ("s", "0.9-quantile of the hitting time over the initial conditions"),
    "hitting_time_q90_low": ("s", "lower end of the 0.9-quantile's confidence interval"),
    "hitting_time_q90_high": ("s", "upper end of the 0.9-quantile's confidence interval"),
    "hitting_time_max_near_miss": ("1", "an initial condition that sets hitting_time_max is a near miss"),
    "near_miss_count": ("1", "initial conditions flagged near_miss"),
    "hitting_time_mean": ("s", "mean hitting time over the converged initial conditions"),
    "converged_fraction": ("1", "fraction of the initial conditions that converged"),
    "failed_fraction": ("1", "fraction of the initial conditions that failed"),
    "peak_control_max": ("rad s-1", "largest peak control over the initial conditions"),
    # Floquet
    "spectral_radius": ("1", "Floquet spectral radius rho of the linearised error system"),
    "efold_time": ("s", "e-folding time T / ln(1/rho) of a small error"),
    "multipliers_real": ("1", "Floquet multipliers, real part"),
    "multipliers_imag": ("1", "Floquet multipliers, imaginary part"),
    "monodromy": ("1", "monodromy matrix of the linearised error system over one period"),
    "steps": ("1", "steps per period at which rho settled"),
    # settle
    "T_estimate": ("s", "largest hitting time found: a lower bound of T(eps, r) (Theorem 2)"),
    "floquet_prediction": ("s", "Floquet prediction T ln(r/eps) / ln(1/rho) of T(eps, r)"),
    "exceedance": ("1", "exceedance bound of T_estimate"),
    "survival": ("1", "Kaplan-Meier estimate of P(hitting time > t)"),
    "survival_low": ("1", "lower end of the survival curve's pointwise band"),
    "survival_high": ("1", "upper end of the survival curve's pointwise band"),
}


def units(name: str) -> str | None:
    entry = VOCABULARY.get(name)
    return entry[0] if entry else None


def _history() -> str:
    when = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
    argv = " ".join(sys.argv) if sys.argv and sys.argv[0] else "python"
    return f"{when} {argv}"


def annotate(ds, *, title: str, config: dict | None = None, history: str | None = None):
    """Give every known variable and coordinate of ``ds`` its units and long_name, the status its
    CF flags, and ``ds`` the global attributes. Returns ``ds`` (changed in place)."""
    for name in list(ds.variables):
        entry = VOCABULARY.get(name)
        if entry is None:
            continue
        u, long_name = entry
        attrs = ds[name].attrs
        attrs.setdefault("long_name", long_name)
        if name == "status":
            attrs.pop("units", None)
            attrs["flag_values"] = np.array([int(s) for s in FINAL] + [int(Status.RUNNING)], np.int8)
            attrs["flag_meanings"] = " ".join(s.label for s in FINAL) + " not_computed"
            continue
        if ds[name].dtype == bool or ds[name].dtype.kind in "US":
            continue  # no units for a flag or a label (xarray writes booleans as int8 with a dtype attr)
        attrs.setdefault("units", u)
        if name == "time":
            attrs.update(standard_name="time", axis="T")
    ds.attrs.update(
        Conventions=CONVENTIONS, title=title, history=history or _history(), source=f"rsjax {__version__}"
    )
    if config is not None:
        ds.attrs["config"] = json.dumps(config, default=_jsonable)
    return ds


def _jsonable(v):
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    return str(v)


def batch_coords(
    shape: tuple, params: dict, x0: np.ndarray | None, n_ic_dims: int = 0, dims: tuple | None = None
) -> tuple[tuple, dict]:
    """Dims and coordinates for a batch of shape ``shape`` with per-trajectory ``params`` (each
    broadcast to ``shape``) and initial states ``x0`` (shape + (5,)).

    The first ``n_ic_dims`` axes (those of the initial states in a product=True batch) are "ic"
    (or "ic_0", "ic_1"...). Of the others, an axis along which exactly one parameter varies, and
    that parameter along no other axis, is named for it and carries its values; an axis along
    which only the initial state varies is "ic"; others are "batch_i". ``dims`` names the axes
    explicitly instead (a parameter's name for an axis of that parameter, as the CLI does for a
    grid of one value). Parameters equal for every trajectory become scalar coordinates; the
    others, coordinates over the dims they vary along."""
    ndim = len(shape)

    def along(a):
        a = np.asarray(a)
        return [i for i in range(ndim) if a.shape[i] > 1 and not np.all(a == np.take(a, [0], axis=i))]

    axes_of = {k: along(params[k]) for k in PARAMS if k in params}
    x_axes = along(x0) if x0 is not None else []
    if dims is None:
        names = [f"batch_{i}" for i in range(ndim)]
        ic_axes = list(range(n_ic_dims)) or [i for i in x_axes if not any(i in a for a in axes_of.values())]
        for i in ic_axes:
            names[i] = "ic" if len(ic_axes) == 1 else f"ic_{ic_axes.index(i)}"
        for i in range(ndim):
            own = [k for k, a in axes_of.items() if a == [i]]
            if (
                i not in ic_axes
                and i not in x_axes
                and len(own) == 1
                and all(i not in a for k, a in axes_of.items() if k != own[0])
            ):
                names[i] = own[0]
        dims = tuple(names)
    elif len(dims) != ndim:
        raise ValueError(f"dims: {len(dims)} names for a batch of {ndim} axes")
    coords = {}
    for k, a in axes_of.items():
        arr = np.asarray(params[k])
        here = [i for i, d in enumerate(dims) if d == k]
        if here and set(a) <= set(here):
            i = here[0]
            coords[k] = (k, arr[tuple(slice(None) if j == i else 0 for j in range(ndim))])
        elif not a:
            coords[k] = float(arr.reshape(-1)[0])
        else:
            keep = tuple(dims[j] for j in a)
            coords[k] = (keep, arr[tuple(slice(None) if j in a else 0 for j in range(ndim))])
    for i, d in enumerate(dims):
        if d == "ic" or d.startswith("ic_"):
            coords[d] = np.arange(shape[i])
    return tuple(dims), coords
