"""gradient(): a metric's value and its derivatives with respect to (k_u, k_v, M, T), validated outside
jit, in either autodiff mode, optionally checked against the other mode and central differences."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ._metrics import PER_SETTING, grid_for, metric, split_name
from ._params import PAPER_X0, Params, params as make_params, positive_scalar, validate_time
from ._reference import PAPER, Reference
from ._rollout import rollout

THETA = ("k_u", "k_v", "M", "T")
MODES = ("reverse", "forward")


def check_x0(x0) -> np.ndarray:
    """An (N, 5) float64 array of finite initial conditions, or ValueError naming initial_state."""
    try:
        a = np.asarray(x0, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"initial_state: must be numbers, got {x0!r}") from None
    if a.ndim == 1:
        a = a[None]
    if a.ndim != 2 or a.shape[1] != 5 or a.shape[0] == 0:
        raise ValueError(f"initial_state: must have shape (5,) or (N, 5), got {np.shape(x0)}")
    if not np.isfinite(a).all():
        raise ValueError("initial_state: contains a non-finite value")
    return a


def check_scalar_params(p) -> Params:
    if p is None:
        p = make_params()
    if not isinstance(p, Params):
        raise ValueError(f"params: expected rsjax.Params, got {type(p).__name__}")
    return Params(*(positive_scalar(n, getattr(p, n)) for n in Params._fields))


@dataclasses.dataclass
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

    def to_dict(self) -> dict:
        fin = (lambda v: float(v) if np.isfinite(v) else None)
        d = {"metric": self.metric, "value": fin(self.value),
             "gradient": {k: fin(v) for k, v in self.gradient.items()}, "params": self.params,
             "mode": self.mode, "config": self.config}
        if self.nan_reason:
            d["nan_reason"] = self.nan_reason
        if self.check is not None:
            d["check"] = self.check
        return d


def _theta_fn(f, p: Params, x0):
    """The metric as a function of the vector (k_u, k_v, M, T), eps held at its value."""
    def g(theta):
        q = Params(theta[0], theta[1], theta[2], theta[3], jnp.asarray(p.eps))
        return f(q, x0)
    return g


def _diagnose(name, p, x0, tf, dt, reference, stiff_limit):
    """Why a metric came out NaN: a trajectory that never entered the eps-ball, or a stiff grid."""
    if split_name(name)[0] in PER_SETTING:
        return "the Floquet rate is not below 1 (no local decay)"
    n_periods, n_p = grid_for(p.T, tf, dt)
    r = jax.jit(jax.vmap(lambda x: rollout(p, x, n_periods=n_periods, steps_per_period=n_p,
                                           reference=reference), in_axes=0))(jnp.asarray(x0))
    stiff = int(np.sum(np.asarray(r.stiff) > stiff_limit))
    missed = int(np.sum(~np.asarray(r.hit)))
    parts = []
    if stiff:
        parts.append(f"{stiff} trajectories need a smaller dt (stiffness bound x h > {stiff_limit:g})")
    if missed:
        parts.append(f"{missed} trajectories did not reach the eps-ball within tf={tf:g} s")
    return "; ".join(parts) or "a non-finite value"


def gradient(name: str, params: Params | None = None, initial_state=None, *, tf: float = 300.0,
             dt: float = 0.01, mode: str = "reverse", reference: Reference = PAPER,
             temperature: float = 1.0, floquet_steps: int = 2048, stiff_limit: float = 1.0,
             check: bool = False, fd_step: float = 1e-5) -> Gradient:
    """The value of metric ``name`` (see rsjax.metric) and its gradient over (k_u, k_v, M, T).

    ``initial_state`` is (5,) or (N, 5) (default: the paper's); per-trajectory metrics on several
    initial conditions need a batch form (mean_NAME, max_NAME, softmax_NAME). With ``check``, the
    other autodiff mode and central differences (relative step ``fd_step``) are computed too, and
    their largest relative disagreement is reported.
    """
    base, how = split_name(name)
    if mode not in MODES:
        raise ValueError(f"mode: must be one of {MODES}, got {mode!r}")
    p = check_scalar_params(params)
    x0 = check_x0(PAPER_X0 if initial_state is None else initial_state)
    tf, dt = validate_time(tf, dt, p.T)
    temperature = positive_scalar("temperature", temperature)
    if base not in PER_SETTING and how is None and x0.shape[0] > 1:
        raise ValueError(f"metric: {name!r} is per trajectory; for {x0.shape[0]} initial "
                         f"conditions use mean_{name}, max_{name} or softmax_{name}")
    f = metric(name, T=p.T, tf=tf, dt=dt, reference=reference, temperature=temperature,
               floquet_steps=floquet_steps, stiff_limit=stiff_limit)
    xj = jnp.asarray(x0[0] if how is None else x0)
    g = _theta_fn(f, p, xj)
    theta = jnp.asarray([p.k_u, p.k_v, p.M, p.T])
    jac = {"reverse": jax.jacrev, "forward": jax.jacfwd}

    def g_and_value(t):
        v = g(t)
        return v, v

    # the value rides along as the derivative's auxiliary output: one pass, one compile
    grad, value = jax.jit(jac[mode](g_and_value, has_aux=True))(theta)
    grad, value = np.asarray(grad), float(value)
    res = Gradient(metric=name, value=value, gradient=dict(zip(THETA, map(float, grad))),
                   params=p._asdict(), mode=mode,
                   config={"tf": tf, "dt": dt, "reference": reference.name, "count": int(x0.shape[0]),
                           "temperature": temperature, "floquet_steps": floquet_steps})
    if not np.isfinite(value):
        res.nan_reason = _diagnose(name, p, x0, tf, dt, reference, stiff_limit)
    if check:
        other = np.asarray(jax.jit(jac[MODES[1 - MODES.index(mode)]](g))(theta))
        steps = fd_step * np.maximum(np.abs(np.asarray(theta)), 1.0)
        shifts = np.concatenate([np.diag(steps), -np.diag(steps)])
        vals = np.asarray(jax.jit(jax.vmap(g))(theta[None] + jnp.asarray(shifts)))
        fd = (vals[:4] - vals[4:]) / (2 * steps)
        scale = np.maximum(np.abs(grad), 1e-12)
        res.check = {"other_mode": dict(zip(THETA, map(float, other))),
                     "finite_difference": dict(zip(THETA, map(float, fd))),
                     "max_rel_diff_other_mode": float(np.max(np.abs(other - grad) / scale)),
                     "max_rel_diff_finite_difference": float(np.max(np.abs(fd - grad) / scale))}
    return res
