# pyright: basic
"""gradient(): a metric's value and its derivatives with respect to (k_u, k_v, M, T), validated outside
jit, in either autodiff mode, optionally checked against the other mode and central differences."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from . import _checks
from ._metrics import PER_SETTING, grid_for, metric, split_name
from ._options import DT, METRIC_STIFF_LIMIT, TF
from ._params import GAINS, PAPER_X0, Params
from ._precision import scoped
from ._reference import PAPER, Reference
from ._rollout import rollout

THETA = GAINS
MODES = ("reverse", "forward")


class NonFiniteMetric(ValueError):
    """A metric is NaN or inf at the point asked: it has no gradient there. ``reason`` says why
    (which trajectories, and what horizon or step would do); ``suggestion`` holds that as a dict,
    e.g. {"tf": 450.0} or {"dt": 0.005}. rsjax tune raises it for a start it cannot use; the CLI
    exits 1 on it."""

    def __init__(self, message: str, reason: str = "", suggestion: dict | None = None):
        super().__init__(message)
        self.reason = reason
        self.suggestion = suggestion or {}


@dataclasses.dataclass(frozen=True)
class Gradient:
    """A metric's value at one parameter setting and its gradient over (k_u, k_v, M, T)."""

    metric: str
    value: float
    gradient: dict
    params: dict
    mode: str
    config: dict
    nan_reason: str | None = None
    check: dict | None = None
    suggestion: dict | None = None  # where value is not finite: a tf or dt that should give one

    @property
    def finite(self) -> bool:
        return bool(np.isfinite(self.value))

    def to_dict(self) -> dict:
        fin = lambda v: float(v) if np.isfinite(v) else None
        d = {
            "metric": self.metric,
            "value": fin(self.value),
            "gradient": {k: fin(v) for k, v in self.gradient.items()},
            "params": self.params,
            "mode": self.mode,
            "config": self.config,
        }
        if self.nan_reason:
            d["nan_reason"] = self.nan_reason
        if self.suggestion:
            d["suggestion"] = self.suggestion
        if self.check is not None:
            d["check"] = self.check
        return d

    def summary(self):
        """The value and gradient (and the check, where run) as a dict that prints as ``rsjax
        grad``'s text (rsjax.Summary)."""
        from ._summary import Summary, gradient_lines

        d = self.to_dict()
        return Summary({k: v for k, v in d.items() if k != "config"}, gradient_lines(self, d))

    def _head(self) -> str:
        p = ", ".join(f"{k}={float(np.asarray(v)):g}" for k, v in self.params.items())
        return f"{self.metric} at {p} ({self.mode} mode)"

    def __repr__(self) -> str:
        from ._summary import short_repr

        return short_repr("Gradient", self._head(), self.summary().lines)

    def _repr_html_(self) -> str:
        from ._summary import html_repr

        return html_repr("Gradient", self._head(), self.summary().lines)


def _theta_fn(f, eps, x0):
    """The metric as a function of the vector (k_u, k_v, M, T), eps held at its value."""

    def g(theta):
        q = Params(theta[0], theta[1], theta[2], theta[3], jnp.asarray(eps))
        return f(q, x0)

    return g


class _Programs:
    """The compiled programs of one metric on one grid: the value with its gradient in each mode,
    and the batched values for central differences. Every value the caller may change (k_u, k_v,
    M, T, eps, the initial conditions) is an argument, not a constant, so a second call with new
    values and the same shapes compiles nothing; jit compiles once per shape of x0."""

    def __init__(self, f):
        self._f = f
        jac = {"reverse": jax.jacrev, "forward": jax.jacfwd}

        def value_and_grad(mode):
            def run(theta, eps, x0):
                g = _theta_fn(self._f, eps, x0)

                def g_and_value(t):
                    v = g(t)
                    return v, v

                # the value rides along as the derivative's auxiliary output: one pass
                return jac[mode](g_and_value, has_aux=True)(theta)

            return jax.jit(run)

        self.value_and_grad = {m: value_and_grad(m) for m in MODES}
        self.values = jax.jit(lambda thetas, eps, x0: jax.vmap(_theta_fn(self._f, eps, x0))(thetas))


@functools.lru_cache(maxsize=64)
def programs(
    name: str,
    grid: tuple,
    reference: Reference,
    temperature: float,
    floquet_steps: int,
    stiff_limit: float,
) -> _Programs:
    """The _Programs of metric ``name`` on ``grid`` (rsjax._metrics.grid_for of T, tf and dt),
    kept per (name, grid, reference, temperature, floquet_steps, stiff_limit) for the process's
    life: a tuning loop or a scan over parameters pays each compilation once."""
    return _Programs(
        metric(
            name,
            grid=grid,
            reference=reference,
            temperature=temperature,
            floquet_steps=floquet_steps,
            stiff_limit=stiff_limit,
        )
    )


@functools.lru_cache(maxsize=16)
def _rollouts(grid: tuple, reference: Reference):
    """The batched rollout on ``grid`` as one compiled program of (params, x0), kept per grid."""
    n_periods, n_p = grid
    return jax.jit(
        jax.vmap(
            lambda p, x: rollout(p, x, n_periods=n_periods, steps_per_period=n_p, reference=reference),
            in_axes=(None, 0),
        )
    )


def _diagnose(name, p, x0, tf, dt, reference, stiff_limit, horizon="tf"):
    """Why a metric came out NaN: a trajectory that never entered the eps-ball, or a stiff grid.
    Returns (reason, suggestion): the suggestion is a horizon (key "tf") long enough for the
    slowest trajectory in rsjax.simulate plus one period, or a step (key "dt") that keeps the
    stiffness bound times h within stiff_limit; ``horizon`` is how the reason names the horizon
    (the caller's parameter: ``tf=450 should do``; the CLI turns these into its flags)."""
    if split_name(name)[0] in PER_SETTING:
        return "the Floquet rate is not below 1 (no local decay)", {}
    r = _rollouts(grid_for(p.T, tf, dt), reference)(Params(*map(jnp.asarray, p)), jnp.asarray(x0))
    worst_stiff = float(np.max(np.asarray(r.stiffness_h)))
    n_stiff = int(np.sum(np.asarray(r.stiffness_h) > stiff_limit))
    missed = ~np.asarray(r.hit)
    n = int(x0.shape[0])
    parts, suggestion = [], {}
    if n_stiff:
        # h scales the bound: a step shrunk by the excess, with a 10% margin, keeps it in the limit
        new_dt = float(f"{0.9 * dt * stiff_limit / worst_stiff:.2g}")
        suggestion["dt"] = new_dt
        parts.append(
            f"{n_stiff} of {n} trajectories need a smaller dt (stiffness bound x h = "
            f"{worst_stiff:.3g} > {stiff_limit:g}); dt={new_dt:g} should do"
        )
    if missed.any():
        from ._simulate import Options, simulate

        long_tf = max(4.0 * tf, 3600.0)
        sol = simulate(x0[missed], p, tf=long_tf, dt=DT, reference=reference, options=Options(records=False))
        msg = f"{int(missed.sum())} of {n} trajectories did not reach the eps-ball within tf={tf:g} s"
        if np.all(sol.converged):
            need = 10.0 * np.ceil((float(np.max(sol.hitting_time)) + p.T) / 10.0)
            suggestion["tf"] = need
            msg += (
                f"; {horizon}={need:g} should do (the slowest enters at "
                f"{float(np.max(sol.hitting_time)):.1f} s in rsjax.simulate)"
            )
        else:
            msg += (
                f"; {int((~sol.converged).sum())} of them do not reach it within {long_tf:g} s "
                "either (no horizon up to that would do)"
            )
        parts.append(msg)
    return "; ".join(parts) or "a non-finite value", suggestion


@scoped  # float64 inside, whatever the caller's JAX (rsjax._precision)
def gradient(
    name: str,
    params: Params | None = None,
    initial_state=None,
    *,
    tf: float = TF,
    dt: float = DT,
    mode: str = "reverse",
    reference: Reference = PAPER,
    temperature: float = 1.0,
    floquet_steps: int = 2048,
    stiff_limit: float = METRIC_STIFF_LIMIT,
    check: bool = False,
    fd_step: float = 1e-5,
) -> Gradient:
    """The value of metric ``name`` (see rsjax.metric) and its gradient over (k_u, k_v, M, T).

    ``initial_state`` is (5,) or (N, 5) (default: the paper's); per-trajectory metrics on several
    initial conditions need a batch form (mean_NAME, max_NAME, softmax_NAME). With ``check``, the
    other autodiff mode and central differences (relative step ``fd_step``) are computed too, and
    their largest relative disagreement is reported.

    Where the metric is NaN or inf (a trajectory that does not reach the eps-ball within tf, a grid
    too coarse for the gains) it has no gradient: every derivative is NaN, never a number, and
    ``nan_reason`` and ``suggestion`` say why and which tf or dt would do.
    """
    base, how = split_name(name)
    if mode not in MODES:
        raise ValueError(f"mode: must be one of {MODES}, got {mode!r}")
    p = _checks.params(params, scalar=True)
    x0 = _checks.initial_state(PAPER_X0 if initial_state is None else initial_state, "list")
    tf, dt = _checks.times(tf, dt, p.T)
    temperature = _checks.positive_scalar("temperature", temperature)
    if base not in PER_SETTING and how is None and x0.shape[0] > 1:
        raise ValueError(
            f"metric: {name!r} is per trajectory; for {x0.shape[0]} initial "
            f"conditions use mean_{name}, max_{name} or softmax_{name}"
        )
    _checks.metric_grid(p.T, tf, dt)
    progs = programs(
        name, grid_for(p.T, tf, dt), reference, float(temperature), int(floquet_steps), float(stiff_limit)
    )
    xj = jnp.asarray(x0[0] if how is None else x0)
    theta = jnp.asarray([p.k_u, p.k_v, p.M, p.T])
    eps = jnp.asarray(p.eps)
    grad, value = progs.value_and_grad[mode](theta, eps, xj)
    grad, value = np.asarray(grad), float(value)
    finite = bool(np.isfinite(value))
    if not finite:
        # a masked NaN differentiates to zero: a metric without a value has no gradient at all
        grad = np.full_like(grad, np.nan)
    res = Gradient(
        metric=name,
        value=value,
        gradient=dict(zip(THETA, map(float, grad))),
        params=p._asdict(),
        mode=mode,
        config={
            "tf": tf,
            "dt": dt,
            "reference": reference.name,
            "count": int(x0.shape[0]),
            "temperature": temperature,
            "floquet_steps": floquet_steps,
        },
    )
    if not finite:
        reason, suggestion = _diagnose(name, p, x0, tf, dt, reference, stiff_limit)
        res = dataclasses.replace(res, nan_reason=reason, suggestion=suggestion)
    if check and finite:
        other = progs.value_and_grad[MODES[1 - MODES.index(mode)]]
        res = dataclasses.replace(res, check=_self_check(progs, other, theta, eps, xj, grad, fd_step))
    return res


def _self_check(progs, other_mode, theta, eps, x0, grad: np.ndarray, fd_step: float) -> dict:
    """The gradient ``grad`` at ``theta`` against the other autodiff mode and central
    differences (steps fd_step relative, at least fd_step absolute), with the largest relative
    differences."""
    other = np.asarray(other_mode(theta, eps, x0)[0])
    steps = fd_step * np.maximum(np.abs(np.asarray(theta)), 1.0)
    shifts = np.concatenate([np.diag(steps), -np.diag(steps)])
    vals = np.asarray(progs.values(theta[None] + jnp.asarray(shifts), eps, x0))
    fd = (vals[:4] - vals[4:]) / (2 * steps)
    scale = np.maximum(np.abs(grad), 1e-12)
    return {
        "other_mode": dict(zip(THETA, map(float, other))),
        "finite_difference": dict(zip(THETA, map(float, fd))),
        "max_rel_diff_other_mode": float(np.max(np.abs(other - grad) / scale)),
        "max_rel_diff_finite_difference": float(np.max(np.abs(fd - grad) / scale)),
    }
