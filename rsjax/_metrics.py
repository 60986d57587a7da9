"""Convergence metrics as differentiable JAX functions of the parameters (k_u, k_v, M, T).

Every per-trajectory metric here is a pure function ``f(params, x0)`` of one parameter setting and
one initial condition; it composes with jax.grad, jax.jacfwd, jax.vmap and jax.jit. ``metric()``
builds one, batched over initial conditions and optionally reduced over them.

The grid is fixed when the metric is built: ``steps_per_period`` steps per period and ``n_periods``
periods, both taken from the concrete T, dt and tf given then. The traced T then scales the grid
(h = T / steps_per_period), so the horizon is n_periods periods of whatever T is being evaluated.

A metric never returns a silent wrong number: it is NaN where the trajectory did not converge within
the horizon (hitting time, surrogate unless extrapolated) and wherever the stiffness bound times h
exceeds ``stiff_limit`` (the fixed grid would not resolve the gains).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from . import _checks
from ._floquet import jacobian
from ._laws import closed_loop
from ._model import State, norm2
from ._options import METRIC_STIFF_LIMIT
from ._params import steps_per_period
from ._reference import PAPER, Reference
from ._rollout import rollout
from ._steppers import hermite
from ._types import Real

PER_TRAJECTORY = ("hitting_time", "settling_surrogate", "cost", "effort", "peak_control")
PER_SETTING = ("spectral_radius", "efold_time")
METRICS = PER_TRAJECTORY + PER_SETTING
"""The names rsjax.metric builds: per trajectory (hitting_time, settling_surrogate, cost, effort,
peak_control...) and per parameter setting (spectral_radius, efold_time); a per-trajectory name
takes a batch form mean_NAME, max_NAME or softmax_NAME."""
REDUCTIONS = ("mean", "max", "softmax")


def _bisect(g, lo, hi, iters=60):
    # g(lo) >= 0 > g(hi): the first-entry step guarantees the bracket
    def body(_, b):
        lo, hi = b
        mid = 0.5 * (lo + hi)
        inside = g(mid) < 0
        return jnp.where(inside, lo, mid), jnp.where(inside, mid, hi)

    return jax.lax.fori_loop(0, iters, body, (lo, hi))[1]


def hitting_time_from(r, params, *, steps_per_period: int, reference: Reference = PAPER):
    """tau from a rollout: the root of g(s) = |x^(t_k + s)|^2 - eps^2 inside the entering step, with
    x^ there the cubic Hermite interpolant of the step's end states and slopes (as the engine locates
    it). Its slope at a grid point is the vector field there from both sides, so tau stays C^1 as
    the crossing moves from one step into the next.

    The root is found by bisection outside the derivative; then one Newton correction, with the
    derivative in s held constant, gives d tau/d theta = -(d g/d theta) / (d g/d s) at tau: the
    implicit function theorem, with the sensitivity of the state at tau carried through the
    integrator by automatic differentiation."""
    h = params.T / steps_per_period
    t_k = r.hit_k * h
    eps2 = params.eps * params.eps

    def ends(p, before, entered, t0, hp):
        # the interpolant's data; computed once, not in every bisection step
        fa = closed_loop(t0, before, p, reference, switch=False)
        fb = closed_loop(t0 + hp, entered, p, reference, switch=False)
        return before, fa, entered, fb, hp

    def g(s, e: tuple[State, State, State, State, Real]):  # e: what ends() returns
        return norm2(hermite(*e, s / e[4])) - eps2

    sg = jax.lax.stop_gradient
    frozen = ends(*jax.tree_util.tree_map(sg, (params, r.before, r.entered, t_k, h)))
    s_star = _bisect(lambda s: g(s, frozen), jnp.zeros_like(frozen[4]), frozen[4])
    slope = jax.jvp(lambda s: g(s, frozen), (s_star,), (jnp.ones_like(s_star),))[1]
    s_star = s_star - g(s_star, ends(params, r.before, r.entered, t_k, h)) / sg(slope)
    inside_at_start = r.hit & (r.hit_k == 0) & (norm2(r.before) < eps2)
    tau = jnp.where(inside_at_start, 0.0 * t_k, t_k + s_star)
    return jnp.where(r.hit, tau, jnp.nan)


def surrogate_from(r, params, *, extrapolate: bool = False):
    """The settling surrogate: the first crossing of log eps by log|x^(kT)|, the period-boundary
    norms joined by straight lines in (t, log|x^|). |x^(kT)| = |x~(kT)| is non-increasing (V is), so
    the crossing is unique, and it moves continuously with the parameters: where tau jumps by a
    half-period, the surrogate does not. Past the horizon it is NaN, or with ``extrapolate`` the last
    period's rate is continued (a finite, differentiable value for optimisers)."""
    y = jnp.log(r.period_n2)
    L = 2.0 * jnp.log(params.eps)
    below = y < L
    j = jnp.argmax(below)
    jm = jnp.maximum(j - 1, 0)
    # j == 0 means x0 already inside (or no crossing): keep the unused branch finite, or its NaN
    # would leak into the gradient through jnp.where
    frac = (y[jm] - L) / jnp.where(j == 0, 1.0, y[jm] - y[j])
    crossed = jnp.where(j == 0, 0.0 * params.T, params.T * (jm + frac))
    K = y.shape[0] - 1
    drop = jnp.maximum(y[K - 1] - y[K], 1e-12)
    beyond = params.T * (K + (y[K] - L) / drop)
    return jnp.where(below.any(), crossed, beyond if extrapolate else jnp.nan)


def monodromy_rk4(params, *, reference: Reference = PAPER, steps: int = 2048):
    """Phi(T) of the variational equation Phi' = A(t) Phi (A from rsjax.floquet.jacobian) by RK4 on
    ``steps`` even steps per period, with the largest h |A(t)|_inf met. Plain matrix products
    differentiate and compile far faster than Magnus' matrix exponentials; rsjax.floquet, adaptive
    and exponential, stays the reference where A is stiff."""
    h = params.T / steps

    def body(i, carry):
        phi, worst = carry
        t = i * h
        a0, a1, a2 = (jacobian(t + c * h, params, reference) for c in (0.0, 0.5, 1.0))
        k1 = a0 @ phi
        k2 = a1 @ (phi + 0.5 * h * k1)
        k3 = a1 @ (phi + 0.5 * h * k2)
        k4 = a2 @ (phi + h * k3)
        worst = jnp.maximum(worst, h * jnp.max(jnp.sum(jnp.abs(a0), axis=1)))
        return phi + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4), worst

    eye = jnp.eye(5, dtype=jnp.result_type(params.T))
    return jax.lax.fori_loop(0, steps, body, (eye, jnp.zeros((), eye.dtype)))


def spectral_radius(
    params, *, reference: Reference = PAPER, steps: int = 2048, stiff_limit: float = METRIC_STIFF_LIMIT
):
    """rho, the largest Floquet multiplier's modulus, from the RK4 monodromy on a fixed number of
    steps per period (rsjax.floquet adapts the steps; they are fixed here to differentiate). NaN
    where h |A|_inf exceeds stiff_limit: the grid would not resolve the linearisation."""
    mono, worst = monodromy_rk4(params, reference=reference, steps=steps)
    rho = jnp.max(jnp.abs(jnp.linalg.eigvals(mono)))
    return jnp.where(worst <= stiff_limit, rho, jnp.nan)


def efold_time(
    params, *, reference: Reference = PAPER, steps: int = 2048, stiff_limit: float = METRIC_STIFF_LIMIT
):
    """T / ln(1/rho); +inf where rho >= 1 (no local decay), as in rsjax.floquet; NaN where rho is
    (the grid does not resolve the linearisation). Neither has a gradient (rsjax.gradient)."""
    rho = spectral_radius(params, reference=reference, steps=steps, stiff_limit=stiff_limit)
    efold = params.T / jnp.log(1.0 / jnp.minimum(rho, 1.0 - 1e-300))
    return jnp.where(rho < 1, efold, jnp.where(jnp.isnan(rho), jnp.nan, jnp.inf))


def reduce(values, how: str, temperature=1.0):
    """Reduce per-trajectory values over their last axis: mean, max, or softmax, the smooth
    upper bound temperature * log(sum exp(v / temperature)) of the max, which exceeds it by at most
    temperature * log(N). A NaN anywhere makes the reduction NaN."""
    if how == "mean":
        return jnp.mean(values, axis=-1)
    if how == "max":
        return jnp.max(values, axis=-1)
    if how == "softmax":
        return temperature * jax.nn.logsumexp(values / temperature, axis=-1)
    raise ValueError(f"reduction: must be one of {REDUCTIONS}, got {how!r}")


def split_name(name: str):
    """'max_hitting_time' -> ('hitting_time', 'max'); 'cost' -> ('cost', None)."""
    for how in REDUCTIONS:
        if name.startswith(how + "_") and name[len(how) + 1 :] in METRICS:
            return name[len(how) + 1 :], how
    if name in METRICS:
        return name, None
    forms = ", ".join(METRICS) + "; batch forms mean_NAME, max_NAME, softmax_NAME"
    raise ValueError(f"metric: unknown metric {name!r} (use one of {forms})")


def grid_for(T: float, tf: float, dt: float) -> tuple[int, int]:
    """(n_periods, steps_per_period) for a metric built at period T, horizon tf and step dt."""
    return max(1, math.ceil(tf / T - 1e-9)), steps_per_period(T, dt)


def value_from(
    base: str, r, params, *, steps_per_period: int, reference: Reference = PAPER, extrapolate: bool = False
):
    """The per-trajectory metric ``base`` (one of PER_TRAJECTORY) from a rollout."""
    if base == "hitting_time":
        return hitting_time_from(r, params, steps_per_period=steps_per_period, reference=reference)
    if base == "settling_surrogate":
        return surrogate_from(r, params, extrapolate=extrapolate)
    return {"cost": r.cost, "effort": r.effort, "peak_control": r.peak}[base]


def metric(
    name,
    *,
    T: float | None = None,
    tf: float | None = None,
    dt: float | None = None,
    reference: Reference = PAPER,
    method: str = "rk4",
    temperature: float = 1.0,
    stiff_limit: float = METRIC_STIFF_LIMIT,
    floquet_steps: int = 2048,
    extrapolate: bool = False,
    grid: tuple[int, int] | None = None,
):
    """Build ``f(params, x0) -> value``, a pure JAX function, for the metric ``name``.

    ``name`` is one of METRICS, optionally prefixed by a reduction over initial conditions
    ("mean_", "max_", "softmax_"), or a tuple of such names: then f returns their values stacked,
    from one shared rollout. ``x0`` is (5,) or (N, 5); per-trajectory metrics are vmapped over its
    leading axis, and reduced if the name asks for it. Per-setting metrics (spectral_radius,
    efold_time) ignore x0. ``params`` holds scalars and may be traced.

    The grid is fixed when the metric is built: the steps per period and the number of periods come
    from the concrete T, tf and dt given here, and the traced T then scales it (h = T / steps per
    period), so the horizon is that many periods of whatever T is evaluated. A metric is NaN,
    never a silent wrong number, where the trajectory did not converge within the horizon and
    wherever the stiffness bound times h exceeds ``stiff_limit``. ``grid``: (n_periods,
    steps_per_period) as grid_for(T, tf, dt) gives them, in place of T, tf and dt (what a metric
    depends on of them: one function serves every (T, tf, dt) of one grid).
    """
    if grid is None:
        if T is None or tf is None or dt is None:
            raise TypeError("metric: needs T, tf and dt (or the grid they make, grid=)")
        _checks.metric_grid(T, tf, dt)
        grid = grid_for(T, tf, dt)
    names = (name,) if isinstance(name, str) else tuple(name)
    parts = [split_name(n) for n in names]
    n_periods, n_p = grid

    def per_trajectory(params, x0):
        r = rollout(params, x0, n_periods=n_periods, steps_per_period=n_p, reference=reference, method=method)
        vals = {}
        for base, _ in parts:
            if base in PER_SETTING or base in vals:
                continue
            v = value_from(
                base, r, params, steps_per_period=n_p, reference=reference, extrapolate=extrapolate
            )
            # a grid too coarse for the gains gives a number the integrator cannot vouch for
            vals[base] = jnp.where(r.stiffness_h <= stiff_limit, v, jnp.nan)
        return vals

    def f(params, x0=None):
        out = []
        traj = None
        if any(base not in PER_SETTING for base, _ in parts):
            x0 = jnp.asarray(x0)
            xb = x0[None] if x0.ndim == 1 else x0
            traj = jax.vmap(per_trajectory, in_axes=(None, 0))(params, xb)
        for base, how in parts:
            if base in PER_SETTING:
                fn = spectral_radius if base == "spectral_radius" else efold_time
                out.append(fn(params, reference=reference, steps=floquet_steps, stiff_limit=stiff_limit))
            elif how is not None:
                assert traj is not None  # a per-trajectory base: the rollout above ran
                out.append(reduce(traj[base], how, temperature))
            else:
                assert traj is not None and x0 is not None  # a per-trajectory base: as above
                out.append(traj[base][0] if x0.ndim == 1 else traj[base])
        return out[0] if isinstance(name, str) else jnp.stack(out)

    return f
