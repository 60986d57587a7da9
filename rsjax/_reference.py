"""Virtual trajectories: the reference class S_M of Definition 1, the paper's pair (5)-(8), a smooth
pair, user-supplied pairs, and the numerical check that a pair really belongs to S_M with (4).

A reference is stored as a *shape* on one unit period, s = t/T in [0, 1), with unit amplitude:
    u_r(t) = M ubar(t/T),  v_r(t) = M vbar(t/T),  x_r(t) = M T xbar(t/T),  y_r(t) = M T ybar(t/T),
where xbar, ybar are the integrals of ubar, vbar from 0 (eq. (2)). Scaling this way lets trajectories
with different M and T share one evaluation of the shape per step when they share steps per period.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from ._types import Real


class RefValues(NamedTuple):
    """(u_r, v_r, x_r, y_r) at one instant; fields are scalars or arrays."""

    u_r: Real
    v_r: Real
    x_r: Real
    y_r: Real


@dataclasses.dataclass(frozen=True, eq=False)
class Reference:
    """A virtual trajectory pair (u_r, v_r) of S_M sharing the period T, with its integrals.

    ``shape(s)`` maps a phase s in [0, 1) to (ubar, vbar, xbar, ybar) at unit M and unit T. It must be
    written with jax.numpy so it can be traced. Instances hash by identity, so a Reference can be a
    static argument of a jitted function.
    """

    name: str
    shape: Callable
    smoothness: str = ""
    # the phases in [0, 1) where the shape may lose smoothness (the paper's pair switches channel at
    # 0 and 1/2): the adaptive path (simulate(tol=)) ends a step on each, so a pair keeps its order
    breaks: tuple = (0.0, 0.5)
    # the same shape written in (sin th, cos th, first) with th = 4 pi s, first = s < 1/2, for a
    # shape made of sines of th switched between the half periods: the adaptive path then carries
    # sin th and cos th as two more components of the state (a harmonic oscillator the pair
    # integrates, reset exactly at each half period) instead of evaluating sines at every stage
    harmonic: Callable | None = None

    def __call__(self, t, M, T) -> RefValues:
        return reference_values(self, t, M, T)


def scale(shape_values, M, T) -> RefValues:
    """Scale unit-period, unit-amplitude shape values to amplitude M and period T."""
    ub, vb, xb, yb = shape_values
    return RefValues(M * ub, M * vb, M * T * xb, M * T * yb)


def reference_values(ref: Reference, t, M, T) -> RefValues:
    """(u_r, v_r, x_r, y_r) at time t for one trajectory."""
    s = jnp.mod(t / T, 1.0)
    return scale(ref.shape(s), M, T)


def _paper_shape(s):
    # (5)-(8) with M = T = 1: one full sine of u_r on the first half period, then one of v_r.
    th = 4.0 * math.pi * s
    return _paper_harmonic(jnp.sin(th), jnp.cos(th), s < 0.5)


def _paper_harmonic(sn, cs, first):
    a = (1.0 - cs) / (4.0 * math.pi)
    zero = jnp.zeros_like(sn)
    return (
        jnp.where(first, sn, zero),
        jnp.where(first, zero, sn),
        jnp.where(first, a, zero),
        jnp.where(first, zero, a),
    )


def _smooth_shape(s):
    # sin^3 pulses instead of sin: the same half-period structure (so (4) holds), but u_r, v_r have
    # zero first and second derivatives at the switching instants, making the reference C^2.
    # The integral of sin^3(th) dth is cos^3(th)/3 - cos(th), hence xbar below.
    th = 4.0 * math.pi * s
    return _smooth_harmonic(jnp.sin(th), jnp.cos(th), s < 0.5)


def _smooth_harmonic(sn, c, first):
    pulse = sn * sn * sn
    a = (2.0 / 3.0 - c + c * c * c / 3.0) / (4.0 * math.pi)
    zero = jnp.zeros_like(sn)
    return (
        jnp.where(first, pulse, zero),
        jnp.where(first, zero, pulse),
        jnp.where(first, a, zero),
        jnp.where(first, zero, a),
    )


PAPER = Reference("paper", _paper_shape, "C0: (5)-(8), kinks at multiples of T/2", harmonic=_paper_harmonic)
"""The paper's virtual trajectory (5)-(8): u_r = M sin(4 pi t / T) on the first half of each period
and v_r on the second; continuous, with kinks at multiples of T/2."""
SMOOTH = Reference(
    "smooth", _smooth_shape, "C2: sin^3 pulses on the same half periods", harmonic=_smooth_harmonic
)
"""A C^2 virtual trajectory in S_M: sin^3 pulses on the same half periods as PAPER."""
REFERENCES = {"paper": PAPER, "smooth": SMOOTH}


def custom_reference(
    u_bar: Callable,
    v_bar: Callable,
    x_bar: Callable | None = None,
    y_bar: Callable | None = None,
    *,
    name: str = "custom",
    check: bool = True,
) -> Reference:
    """A reference from unit-period, unit-amplitude shapes ubar(s), vbar(s), s in [0, 1).

    If the integrals xbar, ybar are not given they are tabulated on a fine grid (Gauss-Legendre per
    cell) and evaluated by cubic Hermite interpolation with the exact slopes ubar, vbar, which keeps
    the interpolation error near 1e-12, well below what fourth-order steps resolve.
    The pair is checked with :func:`check_reference` unless ``check=False``.
    """
    for nm, f in (("u_bar", u_bar), ("v_bar", v_bar)):
        if not callable(f):
            raise ValueError(f"{nm}: must be a callable of the phase s in [0, 1)")
    xf = x_bar if x_bar is not None else _tabulated_integral(u_bar)
    yf = y_bar if y_bar is not None else _tabulated_integral(v_bar)

    def shape(s):
        ub = u_bar(s)
        return (ub, v_bar(s) + 0 * ub, xf(s) + 0 * ub, yf(s) + 0 * ub)

    ref = Reference(name, shape, "user-supplied")
    if check:
        check_reference(ref)
    return ref


_CELLS = 2048


def _tabulated_integral(f: Callable) -> Callable:
    nodes, weights = np.polynomial.legendre.leggauss(8)
    edges = np.linspace(0.0, 1.0, _CELLS + 1)
    mid, half = 0.5 * (edges[1:] + edges[:-1]), 0.5 * (edges[1:] - edges[:-1])
    pts = mid[:, None] + half[:, None] * nodes[None, :]
    vals = np.asarray(f(jnp.asarray(pts)), dtype=np.float64).reshape(pts.shape)
    cell = (vals * weights[None, :]).sum(axis=1) * half
    F = jnp.asarray(np.concatenate([[0.0], np.cumsum(cell)]))
    dF = jnp.asarray(np.asarray(f(jnp.asarray(edges)), dtype=np.float64))
    step = 1.0 / _CELLS

    def integral(s):
        q = jnp.clip(s * _CELLS, 0.0, _CELLS - 1e-9)
        i = jnp.floor(q).astype(jnp.int32)
        th = q - i
        h00 = (1 + 2 * th) * (1 - th) ** 2
        h10 = th * (1 - th) ** 2
        h01 = th * th * (3 - 2 * th)
        h11 = th * th * (th - 1)
        return h00 * F[i] + h10 * step * dF[i] + h01 * F[i + 1] + h11 * step * dF[i + 1]

    return integral


def _check_controls(name: str, ub: np.ndarray, vb: np.ndarray, tol: float) -> None:
    """check_reference's conditions on the controls u_r, v_r (unit shape, on a grid of one
    period): continuous, zero mean, reaching +1 and -1."""
    coarse = slice(None, None, 16)
    for nm, v in zip(("u_r", "v_r"), (ub, vb)):
        wrap = np.append(v, v[0])
        jump_fine = np.abs(np.diff(wrap)).max()
        jump_coarse = np.abs(np.diff(np.append(v[coarse], v[0]))).max()
        # A continuous function's largest step between neighbours shrinks with the grid; a jump does not.
        if jump_fine > 1e-3 and jump_fine > 0.5 * jump_coarse:
            raise ValueError(
                f"reference {name!r}: {nm} is not continuous "
                f"(a jump of {jump_fine:.3g} does not shrink as the grid is refined)"
            )
    for nm, v in zip(("u_r", "v_r"), (ub, vb)):
        mean = v.mean()
        if abs(mean) > tol:
            raise ValueError(
                f"reference {name!r}: {nm} does not have zero mean over the period "
                f"(mean {mean:.3g} M); Definition 1, condition 1"
            )
        if abs(v.max() - 1.0) > tol or abs(v.min() + 1.0) > tol:
            raise ValueError(
                f"reference {name!r}: {nm} must reach +M and -M (Definition 1, "
                f"condition 2); its range is [{v.min():.6g}, {v.max():.6g}] M"
            )


def check_reference(ref: Reference, n: int = 1 << 16, tol: float = 1e-6) -> None:
    """Check numerically that ``ref`` is a valid pair of S_M with condition (4).

    Raises ValueError naming the first failed condition: zero mean over the period, reaching +M and
    -M (unit shape: +1 and -1), continuity, periodicity, consistency of xbar/ybar with the integrals
    of ubar/vbar, and (4) x_r v_r = 0 everywhere.
    """
    s = np.arange(n) / n
    try:
        vals = [np.asarray(a, dtype=np.float64) * np.ones(n) for a in ref.shape(jnp.asarray(s))]
    except Exception as e:  # a shape that cannot even be evaluated is refused, not propagated
        raise ValueError(f"reference {ref.name!r}: shape(s) could not be evaluated: {e}") from None
    names = ("u_r", "v_r", "x_r", "y_r")
    for nm, v in zip(names, vals):
        if not np.all(np.isfinite(v)):
            raise ValueError(f"reference {ref.name!r}: {nm} is not finite everywhere")
    ub, vb, xb, yb = vals
    ends = [
        float(np.asarray(a, dtype=np.float64).reshape(-1)[0]) for a in ref.shape(jnp.asarray([1.0 - 1e-12]))
    ]

    def periodic(i):
        if abs(ends[i] - vals[i][0]) > 1e-6 * max(1.0, np.abs(vals[i]).max()):
            raise ValueError(
                f"reference {ref.name!r}: {names[i]} is not periodic (value at the end "
                f"of the period {ends[i]:.6g} != value at its start {vals[i][0]:.6g})"
            )

    periodic(0)
    periodic(1)
    _check_controls(ref.name, ub, vb, tol)
    for nm, f, F in (("x_r", ub, xb), ("y_r", vb, yb)):
        # trapezoid integral of the control on the fine grid against the stored integral
        cum = np.concatenate([[0.0], np.cumsum(0.5 * (f[1:] + f[:-1]) / n)])
        err = np.abs(cum - F).max()
        if err > 1e-6 or abs(F[0]) > 1e-9:
            raise ValueError(
                f"reference {ref.name!r}: {nm} is not the integral of its control from 0 "
                f"(eq. (2)); largest difference {err:.3g}"
            )
    periodic(2)
    periodic(3)
    bad = np.abs(xb * vb)
    if bad.max() > 1e-9:
        i = int(bad.argmax())
        raise ValueError(
            f"reference {ref.name!r}: condition (4) x_r v_r = 0 fails at s = {s[i]:.6g} "
            f"(x_r v_r = {xb[i] * vb[i]:.3g} M^2 T)"
        )
