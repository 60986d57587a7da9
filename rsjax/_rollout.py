"""A differentiable rollout of the tracking closed loop for ONE trajectory: the pure function the
convergence metrics (rsjax._metrics) are built on.

The batched engine (rsjax._engine) stops lanes early, compacts them and adapts substeps; none of that
is differentiable. This rollout instead runs a fixed number of periods on a fixed grid of n_p steps
per period, h = T / n_p, so every quantity is a smooth function of (k_u, k_v, M, T) and of x0. It
collects, in one pass, what every metric needs:

- |x^(kT)|^2 at each period boundary (the settling surrogate),
- the grid states on both ends of the step that first enters the eps-ball, and its index (the
  hitting time, located inside that step and differentiated by the implicit function theorem),
- the integrals of |x^|^2 and u^2 + v^2 by the method's own quadrature (RK4 on the augmented ODE),
- the peak control before the hitting time, as the engine records it,
- the largest stiffness bound x h met, so a metric from a grid too coarse for the gains is refused.

Each period is a jax.checkpoint: reverse mode stores one carry per period and recomputes the steps
of one period at a time, so memory grows with the number of periods, not of steps.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._model import State, norm2, stiffness
from ._reference import PAPER, Reference, reference_values
from ._steppers import TABLEAUX, rk_step
from ._types import Real


class Rollout(NamedTuple):
    """What one trajectory's rollout collects; see the module docstring."""

    final: State  # the state after n_periods periods (tracking law throughout)
    period_n2: Real  # (n_periods + 1,) |x^(kT)|^2, k = 0..n_periods
    hit: Real  # bool: some grid point lies inside the eps-ball
    hit_k: Real  # int: index of the step that enters it (valid if hit)
    before: State  # the grid state at the start of that step
    entered: State  # and at its end, the first grid state inside the ball
    cost: Real  # integral of |x^|^2 dt over the whole horizon
    effort: Real  # integral of u^2 + v^2 dt over the whole horizon
    peak: Real  # max(|u|, |v|) on the grid points before the hit (the horizon if no hit)
    stiffness_h: Real  # max over steps of the stiffness bound times h


def _integrals(tab, s: State, stages: list, ctrls, h):
    """One step's increments of the cost and effort integrals, by the method's own quadrature:
    the stage states (s itself for the first stage) give |x^|^2 at the method's nodes, so the cost
    is integrated exactly as if it were a sixth state of the ODE."""
    n2_nodes = [norm2(s)] + [norm2(tree[0]) for tree in stages[1:]]
    d_cost = h * sum(b * n2 for b, n2 in zip(tab.b, n2_nodes))
    d_effort = h * sum(b * (u * u + v * v) for b, (u, v) in zip(tab.b, ctrls))
    return d_cost, d_effort


def _step(carry: tuple, tab, reference: Reference, params, h, eps2) -> tuple:
    """One step of the rollout's scan: the state advanced, the integrals and the peak control
    accumulated, and the step that first enters the eps-ball recorded (see Rollout)."""
    s, k, hit, hit_k, before, entered, cost, effort, peak, stiffness_h = carry
    t = k * h
    refs = [reference_values(reference, t + c * h, params.M, params.T) for c in tab.c]
    stages = []

    def mark(tree):
        stages.append(tree)
        return tree

    new, ctrls = rk_step(tab, s, refs, params.k_u, params.k_v, h, mark)
    d_cost, d_effort = _integrals(tab, s, stages, ctrls, h)
    u1, v1 = ctrls[0]
    peak = jnp.where(hit, peak, jnp.maximum(peak, jnp.maximum(jnp.abs(u1), jnp.abs(v1))))
    stiffness_h = jnp.maximum(stiffness_h, h * stiffness(s, refs[0], params.k_u, params.k_v, v1))
    enters = ~hit & (norm2(new) < eps2)
    before = State(*(jnp.where(enters, a, b) for a, b in zip(s, before)))
    entered = State(*(jnp.where(enters, a, b) for a, b in zip(new, entered)))
    hit_k = jnp.where(enters, k, hit_k)
    hit = hit | enters
    return (new, k + 1, hit, hit_k, before, entered, cost + d_cost, effort + d_effort, peak, stiffness_h)


def rollout(
    params, x0, *, n_periods: int, steps_per_period: int, reference: Reference = PAPER, method: str = "rk4"
) -> Rollout:
    """Run the tracking closed loop (1) + (13)-(14) from x0 (a length-5 array) for n_periods periods
    at h = T / steps_per_period. ``params`` is an rsjax.Params of scalars (traced, differentiable)."""
    tab = TABLEAUX[method]
    n_p = steps_per_period
    h = params.T / n_p
    eps2 = params.eps * params.eps
    # the state in the precision the step computes in (x0's, or the parameters' where wider), so
    # that the loop's carry keeps one dtype
    dtype = jnp.result_type(x0, *params)
    s0 = State(*(jnp.asarray(x0[i], dtype) for i in range(5)))
    zero = jnp.zeros((), dtype)

    def one_step(carry, _):
        return _step(carry, tab, reference, params, h, eps2), None

    @jax.checkpoint
    def one_period(carry, _):
        carry, _ = jax.lax.scan(one_step, carry, None, length=n_p)
        return carry, norm2(carry[0])

    carry0 = (
        s0,
        jnp.zeros((), jnp.int32),
        jnp.asarray(norm2(s0) < eps2),
        jnp.zeros((), jnp.int32),
        s0,
        s0,
        zero,
        zero,
        zero,
        zero,
    )
    carry, n2 = jax.lax.scan(one_period, carry0, None, length=n_periods)
    s, _, hit, hit_k, before, entered, cost, effort, peak, stiffness_h = carry
    return Rollout(
        final=s,
        period_n2=jnp.concatenate([norm2(s0)[None], n2]),
        hit=hit,
        hit_k=hit_k,
        before=before,
        entered=entered,
        cost=cost,
        effort=effort,
        peak=peak,
        stiffness_h=stiffness_h,
    )
