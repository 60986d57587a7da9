"""tune(): gradient-based tuning of (k_u, k_v, M, T) with optax, judged by plain simulation.

The optimiser sees a differentiable metric on the fixed-grid rollout (rsjax._metrics), by default the
soft-max over the training initial conditions of the settling surrogate (continued past a short
horizon at the last period's rate, so it is finite and smooth everywhere the loop converges). The
parameters move in log space, so they stay positive, and are clipped to a box. An optional bound U
on the peak control max(|u|, |v|) enters as the penalty weight * max(0, peak/U - 1)^2; the result
is the best iterate that keeps the bound, in the rollout and then in plain simulation.

Nothing the optimiser reports is taken as the result: the verdict is the worst hitting time from
rsjax.simulate, the stiffness-safe engine at the user's dt, on the training initial conditions and on
a fresh held-out set, at the starting and the final parameters.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from . import _checks
from ._gradient import THETA
from ._metrics import reduce, split_name, value_from
from ._options import DT, TF, TUNE_DT, TUNE_HORIZON, TUNE_STIFF_LIMIT
from ._params import Params, steps_per_period
from ._precision import scoped
from ._reference import PAPER, Reference
from ._rollout import rollout

TUNE_METRICS = (
    "softmax_settling_surrogate",
    "max_settling_surrogate",
    "mean_settling_surrogate",
    "mean_cost",
    "softmax_hitting_time",
)
DEFAULT_BOUNDS = {"k_u": (0.1, 20.0), "k_v": (0.1, 20.0), "M": (0.1, 10.0), "T": (1.0, 20.0)}


@dataclasses.dataclass(frozen=True, eq=False)
class Tuning:
    """Where the tuner started and ended, the path between, and the plain-simulation verdict."""

    metric: str
    initial: dict
    final: dict
    history: list  # per accepted step: {"k_u", "k_v", "M", "T", "loss", "metric", "peak"}
    final_step: int  # the history entry reported as final (see _pick_final)
    worst_hitting_time_initial: float
    worst_hitting_time_final: float
    peak_control_initial: float
    peak_control_final: float
    held_out: dict  # the same four numbers on the held-out initial conditions
    peak_control_bound: float | None
    config: dict

    def to_dict(self) -> dict:
        def fin(v):
            return float(v) if v is not None and np.isfinite(v) else None

        return {
            "metric": self.metric,
            "initial": self.initial,
            "final": self.final,
            "worst_hitting_time_initial": fin(self.worst_hitting_time_initial),
            "worst_hitting_time_final": fin(self.worst_hitting_time_final),
            "peak_control_initial": fin(self.peak_control_initial),
            "peak_control_final": fin(self.peak_control_final),
            "held_out": {k: fin(v) for k, v in self.held_out.items()},
            "peak_control_bound": self.peak_control_bound,
            "improvement": fin(self.worst_hitting_time_initial / self.worst_hitting_time_final)
            if self.worst_hitting_time_final
            else None,
            "steps": len(self.history) - 1,
            "final_step": self.final_step,
            "history": self.history,
            "config": self.config,
        }

    def summary(self):
        """Start, result and the plain-simulation verdict (training and held-out) as a dict that
        prints as ``rsjax tune``'s text (rsjax.Summary); the path is in ``history``."""
        from ._summary import Summary, tuning_lines

        d = self.to_dict()
        return Summary({k: v for k, v in d.items() if k not in ("history", "config")}, tuning_lines(d))

    def _head(self) -> str:
        return f"{self.metric}, {len(self.history) - 1} steps on {self.config['count']} ICs"

    def __repr__(self) -> str:
        from ._summary import short_repr

        return short_repr("Tuning", self._head(), self.summary().lines)

    def _repr_html_(self) -> str:
        from ._summary import html_repr

        return html_repr("Tuning", self._head(), self.summary().lines)

    def plot(self, landscape=None, ax=None):
        """The optimisation path in the (M, T) and (k_u, k_v) planes (two axes). ``landscape``, a
        2-D sweep Dataset from rsjax.run_sweep over (M, T) or over (k_u, k_v), is drawn beneath
        the path in its plane: the worst hitting time on the sweep's initial conditions. ``ax``: a
        pair of axes to draw on (default a new figure). Returns the matplotlib Figure."""
        from ._plot._tune import plot_tuning_path

        return plot_tuning_path(self, landscape, ax)


class _progress:
    """tune's ``progress``: False/None (nothing), True (a tqdm bar over the steps) or a callable
    taking (step, history entry)."""

    def __init__(self, progress, steps):
        self.bar = self.fn = None
        if callable(progress):
            self.fn = progress
        elif progress is not None:
            from tqdm import tqdm

            self.bar = tqdm(
                total=steps + 1,
                desc="tune",
                unit="step",
                disable=not _checks.boolean("progress", progress),
                dynamic_ncols=True,
            )

    def __call__(self, done, entry):
        if self.fn is not None:
            self.fn(done, entry)
        elif self.bar is not None:
            self.bar.set_postfix_str(f"loss {entry['loss']:.4g} peak {entry['peak']:.4g}", refresh=False)
            self.bar.update(1)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def _check_bounds(bounds):
    out = dict(DEFAULT_BOUNDS)
    for k, v in (bounds or {}).items():
        if k not in out:
            raise ValueError(f"bounds: unknown parameter {k!r} (use {', '.join(THETA)})")
        if np.shape(v) != (2,):
            raise ValueError(f"bounds.{k}: must be a (lower, upper) pair, got {v!r}")
        lo, hi = (_checks.positive_scalar(f"bounds.{k}", x) for x in v)
        if lo >= hi:
            raise ValueError(f"bounds.{k}: lower {lo:g} must be below upper {hi:g}")
        out[k] = (lo, hi)
    return out


def _refuse_start(metric, p, x0, horizon, h, reference, stiff_limit, loss, g):
    """The start gives no finite loss or gradient: refuse it, saying why and what would do."""
    from ._gradient import NonFiniteMetric, _diagnose

    what = "loss" if not np.isfinite(float(loss)) else "loss's gradient"
    reason, suggestion = _diagnose(
        metric, p, np.asarray(x0), horizon, h, reference, stiff_limit, horizon="horizon"
    )
    if "tf" in suggestion:
        suggestion = {"horizon": suggestion.pop("tf"), **suggestion}
    raise NonFiniteMetric(
        f"params: the tuning {what} ({metric}) is not finite at the starting "
        f"point, so there is no gradient to start from: {reason}",
        reason,
        suggestion,
    )


@functools.lru_cache(maxsize=32)
def _loss_program(metric: str, n_periods: int, n_p: int, bounded: bool, reference: Reference):
    """The tuning loss and its gradient in log-parameters as one compiled program of (th, x0, eps,
    bound, weight, temperature), kept per (metric, grid, whether there is a bound, reference) for
    the process's life: every value a run may change is an argument, so a second tune() with new
    values and the same shapes compiles nothing (jit compiles once per shape of x0)."""
    base, how = split_name(metric)
    assert how is not None  # tune() takes only TUNE_METRICS, each a batch form (mean_, max_, softmax_)

    def loss(th, x0, eps, bound, weight, temperature):
        e = jnp.exp(th)
        p = Params(e[0], e[1], e[2], e[3], eps)

        def one(a):
            r = rollout(p, a, n_periods=n_periods, steps_per_period=n_p, reference=reference)
            v = value_from(base, r, p, steps_per_period=n_p, reference=reference, extrapolate=True)
            return v, r.peak, r.stiffness_h

        v, peaks, stiffness_h = jax.vmap(one)(x0)
        m = reduce(v, how, temperature)
        peak = jnp.max(peaks)
        pen = weight * jnp.maximum(0.0, peak / bound - 1.0) ** 2 if bounded else 0.0
        return m + pen, (m, peak, jnp.max(stiffness_h))

    return jax.jit(jax.value_and_grad(loss, has_aux=True))


def _loss_fn(
    metric: str,
    x0,
    n_periods: int,
    n_p: int,
    eps: float,
    bound,
    weight: float,
    temperature: float,
    reference: Reference,
):
    """The loss and gradient of th on ``n_p`` steps per period for this run's values."""
    prog = _loss_program(metric, n_periods, n_p, bound is not None, reference)
    args = tuple(jnp.asarray(v) for v in (x0, eps, 1.0 if bound is None else bound, weight, temperature))
    return lambda th: prog(th, *args)


def _verdict(x0, p: Params, tf, dt, reference):
    from ._simulate import simulate

    sol = simulate(x0, p, tf=tf, dt=dt, reference=reference)
    ht = np.where(sol.converged, sol.hitting_time, np.inf)  # a miss is worse than any hit
    return float(np.max(ht)), float(np.max(sol.peak_control))


def _pick_final(history, start, x0, bound, tf, dt, reference, as_params, tries: int = 4):
    """The result: without a bound, the last iterate. With one, the soft penalty lets iterates lie
    a hair outside, so take the iterates whose rollout peak keeps the bound, best metric first, and
    return the first whose plainly simulated peak keeps it too (else the start, whose verdict
    ``start`` is already known)."""
    if bound is None:
        last = history[-1]
        return (last, *_verdict(x0, as_params(last), tf, dt, reference))
    order = sorted(range(1, len(history)), key=lambda i: history[i]["metric"])
    for i in [i for i in order if history[i]["peak"] <= bound][:tries]:
        w, pk = _verdict(x0, as_params(history[i]), tf, dt, reference)
        if pk <= bound:
            return history[i], w, pk
    return (history[0], *start)


def _check_peak_bound(bound):
    """peak_control_bound: None, a positive number, or "initial" (the start's own peak control)."""
    if isinstance(bound, str):
        if bound != "initial":
            raise ValueError(
                "peak_control_bound: a number, or 'initial' for the starting "
                f"parameters' own peak control; got {bound!r}"
            )
        return bound
    return None if bound is None else _checks.positive_scalar("peak_control_bound", bound)


def _held_out(ho, first: Params, last: Params, verify_tf, verify_dt, reference) -> dict:
    """The verdict (worst hitting time, peak control) on the held-out set, at the start and the
    final point."""
    hw0, hp0 = _verdict(ho, first, verify_tf, verify_dt, reference)
    hw1, hp1 = _verdict(ho, last, verify_tf, verify_dt, reference)
    return {
        "count": int(ho.shape[0]),
        "worst_hitting_time_initial": hw0,
        "worst_hitting_time_final": hw1,
        "peak_control_initial": hp0,
        "peak_control_final": hp1,
    }


def _descend(vg, th, box, opt, steps, stiff_limit, n_p0, report, *, start_params, refuse) -> list:
    """Adam in log-parameters from ``th``, clipped to ``box`` (log bounds), for ``steps`` steps;
    returns the history, one entry per accepted step (the first is the start, exactly
    ``start_params``). ``vg(n_p)`` is the loss and gradient on n_p steps per period: the grid is
    refined (halved) while the stiffness bound times h exceeds ``stiff_limit``, coarsened back
    once it is well inside, never below n_p0. A step with a non-finite loss or gradient is undone
    and the learning rate halved (given up below 1e-3 of it); at the start, ``refuse(n_p, loss,
    g)`` raises instead."""
    lo, hi = box
    state = opt.init(th)
    n_p = n_p0
    scale = 1.0
    history = []
    prev = None
    done = 0
    while done <= steps:
        (loss, (m, peak, stiffness_h)), g = vg(n_p)(th)
        if float(stiffness_h) > stiff_limit and n_p < 1 << 16:
            n_p *= 2
            continue
        if float(stiffness_h) < stiff_limit / 3 and n_p // 2 >= n_p0:
            # the iterate left the stiff region: the coarser grid is safe again and twice as cheap
            (l2, aux2), g2 = vg(n_p // 2)(th)
            if float(aux2[2]) <= stiff_limit:
                n_p //= 2
                (loss, (m, peak, stiffness_h)), g = (l2, aux2), g2
        if not (np.isfinite(float(loss)) and np.all(np.isfinite(np.asarray(g)))):
            if not history:
                refuse(n_p, loss, g)
            assert prev is not None  # refuse() raised, or an accepted step (history) set prev
            th, state = prev
            scale *= 0.5
            if scale < 1e-3:
                break
            continue
        # the first entry is the caller's start exactly, not exp(log(start))
        e = start_params if not history else np.exp(np.asarray(th))
        history.append(
            {
                **dict(zip(THETA, map(float, e))),
                "loss": float(loss),
                "metric": float(m),
                "peak": float(peak),
                "steps_per_period": n_p,
            }
        )
        report(done, history[-1])
        if done == steps:
            break
        prev = (th, state)
        upd, state = opt.update(g, state)
        th = jnp.clip(th + scale * upd, lo, hi)
        done += 1
    return history


@scoped  # float64 inside, whatever the caller's JAX (rsjax._precision)
def tune(
    initial_state,
    params: Params | None = None,
    *,
    metric: str = "softmax_settling_surrogate",
    peak_control_bound: float | str | None = None,
    steps: int = 60,
    learning_rate: float = 0.1,
    bounds: dict | None = None,
    horizon: float = TUNE_HORIZON,
    dt: float = TUNE_DT,
    verify_dt: float = DT,
    verify_tf: float = TF,
    held_out=None,
    temperature: float = 5.0,
    penalty_weight: float = 1e4,
    stiff_limit: float = TUNE_STIFF_LIMIT,
    reference: Reference = PAPER,
    progress: bool | Callable = False,
) -> Tuning:
    """Minimise ``metric`` over (k_u, k_v, M, T) from ``params`` (default: the paper's) with Adam.

    ``initial_state`` (N, 5) are the training initial conditions, ``held_out`` (M, 5) the fresh ones
    the result is verified on. The optimiser's rollout runs ``horizon`` seconds on a grid of step
    <= dt; where the stiffness bound times h exceeds ``stiff_limit``, the grid is refined (halved) and
    the step retried, and a step that produces a non-finite loss is undone and the learning rate
    halved. The verdict (worst hitting time, peak control) is by rsjax.simulate over ``verify_tf``
    at ``verify_dt``.

    ``progress``: as everywhere in rsjax, True shows a tqdm bar (here over the steps, with the loss
    and peak control as its postfix) on stderr; a callable is also accepted, called after each
    accepted step with (step, history entry) (the CLI logs each step this way).
    """
    import optax

    if metric not in TUNE_METRICS:
        raise ValueError(f"metric: tuning supports {', '.join(TUNE_METRICS)}; got {metric!r}")
    x0 = _checks.initial_state(initial_state, "list")
    ho = None if held_out is None else _checks.initial_state(held_out, "list", name="held_out")
    steps = _checks.integer("steps", steps, minimum=0)
    learning_rate = _checks.positive_scalar("learning_rate", learning_rate)
    peak_control_bound = _check_peak_bound(peak_control_bound)
    p, box, horizon, dt, verify_tf, verify_dt = _check_grid(params, bounds, horizon, dt, verify_tf, verify_dt)

    # the start's verdict on the training set, and its own peak control as the bound if asked
    start = _verdict(x0, p, verify_tf, verify_dt, reference)
    if peak_control_bound == "initial":
        peak_control_bound = start[1]
    lo = jnp.log(jnp.asarray([box[k][0] for k in THETA]))
    hi = jnp.log(jnp.asarray([box[k][1] for k in THETA]))
    # the period count is fixed for the whole run (one compile per grid); the horizon in seconds
    # follows T, which is why the surrogate is continued past it rather than cut off
    n_periods = max(2, math.ceil(horizon / p.T))
    n_p0 = steps_per_period(p.T, dt)
    # aim half a percent inside the bound: the penalty is soft, the bound is not
    aim = None if peak_control_bound is None else 0.995 * peak_control_bound
    loss = functools.cache(
        lambda n_p: _loss_fn(
            metric, jnp.asarray(x0), n_periods, n_p, p.eps, aim, penalty_weight, temperature, reference
        )
    )
    refuse = lambda n_p, value, g: _refuse_start(
        metric, p, x0, horizon, p.T / n_p, reference, stiff_limit, value, g
    )
    report = _progress(progress, steps)
    th = jnp.log(jnp.asarray([p.k_u, p.k_v, p.M, p.T]))
    opt = optax.adam(learning_rate)
    start_params = [getattr(p, k) for k in THETA]
    history = _descend(
        loss, th, (lo, hi), opt, steps, stiff_limit, n_p0, report, start_params=start_params, refuse=refuse
    )
    report.close()

    def as_params(d):
        return Params(d["k_u"], d["k_v"], d["M"], d["T"], p.eps)

    first = history[0]
    w0, pk0 = start
    last, w1, pk1 = _pick_final(
        history, start, x0, peak_control_bound, verify_tf, verify_dt, reference, as_params
    )
    held = (
        {}
        if ho is None
        else _held_out(ho, as_params(first), as_params(last), verify_tf, verify_dt, reference)
    )
    return _tuning(
        metric, history, first, last, (w0, pk0, w1, pk1), held, peak_control_bound,
        dict(count=int(x0.shape[0]), horizon=horizon, dt=dt, verify_dt=verify_dt, verify_tf=verify_tf,
             learning_rate=learning_rate, temperature=temperature, penalty_weight=penalty_weight,
             stiff_limit=stiff_limit, bounds=box, eps=p.eps, reference=reference.name),
    )  # fmt: skip


def _check_grid(params, bounds, horizon, dt, verify_tf, verify_dt) -> tuple:
    """The start, the bounds and the two grids (the optimiser's, the verdict's), checked; the start
    inside its bounds."""
    p = _checks.params(params, scalar=True)
    box = _check_bounds(bounds)
    horizon = _checks.positive_scalar("horizon", horizon)
    _, dt = _checks.times(horizon, dt, box["T"][0])
    verify_tf, verify_dt = _checks.times(verify_tf, verify_dt, box["T"][0])
    for k in THETA:
        lo, hi = box[k]
        if not lo <= getattr(p, k) <= hi:
            raise ValueError(
                f"{k}: the starting value {getattr(p, k):g} is outside its bounds [{lo:g}, {hi:g}]"
            )
    return p, box, horizon, dt, verify_tf, verify_dt


def _tuning(metric, history, first, last, verdicts, held, peak_control_bound, config) -> Tuning:
    w0, pk0, w1, pk1 = verdicts

    def pick(d):
        return {k: d[k] for k in THETA}

    return Tuning(
        metric=metric,
        initial=pick(first),
        final=pick(last),
        history=history,
        final_step=history.index(last),
        worst_hitting_time_initial=w0,
        worst_hitting_time_final=w1,
        peak_control_initial=pk0,
        peak_control_final=pk1,
        held_out=held,
        peak_control_bound=peak_control_bound,
        config=config,
    )
