"""Independent adaptive reference solves of ONE trajectory of the closed loop (1) + (16)-(17).

Used by the tests to check rsjax.simulate, by rsjax bench, and by settle(verify=True) to re-solve
its worst case. Under (16)-(17) the state freezes the first time
|x^| reaches eps, so both solvers integrate the tracking closed loop (1) + (13)-(14) and stop at
the event |x^|^2 = eps^2 (a downcrossing), located by the solver's root finding on its dense output.

- :func:`scipy_hitting_time`: scipy.integrate.solve_ivp with a terminal event. For the paper's
  reference (5)-(8) the right-hand side is an independent numpy transcription of the paper's
  equations (1), (13)-(14), (5)-(8) (not rsjax's kernels); any other reference goes through
  rsjax.closed_loop. The integration is split at the multiples of T/2, where (5)-(8) have kinks,
  and each half period is solved on its own so no step straddles a kink. Implicit methods (Radau,
  BDF, LSODA) get the jacobian from jax.jacfwd of rsjax.closed_loop, jitted.
- :func:`diffrax_hitting_time`: diffrax.diffeqsolve of rsjax.closed_loop(..., switch=False) with
  a diffrax.Event located by optimistix.Newton, PID step sizes and the kinks passed as jump_ts.

Both take params as an rsjax.Params of floats and return ``(t_hit or None, state_at_stop)``: the
state at the event, or at tf if the ball is not reached by then.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import Any

import numpy as np

from . import _checks
from ._laws import closed_loop
from ._model import State
from ._options import TF
from ._params import Params
from ._reference import PAPER, Reference

__all__ = ["scipy_hitting_time", "diffrax_hitting_time", "paper_rhs"]

SCIPY_METHODS = ("RK45", "DOP853", "LSODA", "Radau", "BDF")
DIFFRAX_SOLVERS = ("tsit5", "kvaerno5", "dopri8")


# ---- the paper's equations in numpy ------------------------------------------------------------


def paper_reference(t: float, M: float, T: float, first: bool):
    """(u_r, v_r, x_r, y_r) of (5)-(8) at time t, on a half period where ``first`` says which branch
    holds (u_r active on [kT, kT + T/2], v_r on [kT + T/2, (k+1)T]). Both branches are T/2-periodic
    in t, so no phase reduction is needed."""
    th = 4.0 * math.pi * t / T
    sn = M * math.sin(th)
    a = (1.0 - math.cos(th)) * M * T / (4.0 * math.pi)
    return (sn, 0.0, a, 0.0) if first else (0.0, sn, 0.0, a)


def paper_rhs(t: float, y, k_u: float, k_v: float, M: float, T: float, first: bool) -> np.ndarray:
    """Right-hand side of (1) under the tracking law (13)-(14) with the paper's reference (5)-(8):
    u = u_r - v_r (z1 + x z2 + y z3) - k_u (x - x_r), v = v_r - k_v (y - y_r + x (z1 + x z2 + y z3))."""
    x, yy, z1, z2, z3 = y
    u_r, v_r, x_r, y_r = paper_reference(t, M, T, first)
    P = z1 + x * z2 + yy * z3
    u = u_r - v_r * P - k_u * (x - x_r)
    v = v_r - k_v * (yy - y_r + x * P)
    xv = x * v
    return np.array([u, v, xv, x * xv, yy * xv])


# ---- jax helpers (jitted once per reference) -----------------------------------------------------


def _jax_rhs_fn(reference: Reference):
    import jax.numpy as jnp

    def f(t, y, p):
        s = State(*(y[i] for i in range(5)))
        return jnp.stack(list(closed_loop(t, s, p, reference, switch=False)))

    return f


@functools.lru_cache(maxsize=16)
def _jitted_rhs_and_jac(reference: Reference):
    import jax

    f = _jax_rhs_fn(reference)
    return jax.jit(f), jax.jit(jax.jacfwd(f, argnums=1))


def scipy_hitting_time(
    x0,
    params: Params,
    reference: Reference = PAPER,
    tf: float = TF,
    method: str = "LSODA",
    rtol: float = 1e-10,
    atol: float = 1e-12,
):
    """First time |x^(t)| = eps of the tracking closed loop from x0, with scipy's solve_ivp.

    Returns ``(t_hit, state_at_hit)``, or ``(None, state_at_tf)`` if the ball is not reached by tf.
    Raises RuntimeError if the integrator fails.
    """
    from scipy.integrate import solve_ivp

    if method not in SCIPY_METHODS:
        raise ValueError(f"method: must be one of {', '.join(SCIPY_METHODS)}, got {method!r}")
    p = _checks.params(params, scalar=True)
    y = _checks.initial_state(x0, "one", name="x0")
    tf = float(tf)
    eps2 = p.eps * p.eps
    if float(y @ y) < eps2:
        return 0.0, y

    implicit = method in ("Radau", "BDF", "LSODA")
    jrhs, jjac = _jitted_rhs_and_jac(reference)

    def jac(t, yv):
        return np.asarray(jjac(t, np.asarray(yv, dtype=np.float64), p), dtype=np.float64)

    def event(t, yv, *args):
        return float(yv @ yv) - eps2

    event.terminal = True
    event.direction = -1

    half = 0.5 * p.T
    n_seg = int(math.ceil(tf / half - 1e-12))

    def reference_rhs(t, yv):
        return np.asarray(jrhs(t, np.asarray(yv, dtype=np.float64), p), dtype=np.float64)

    t0 = 0.0
    for k in range(n_seg):
        t1 = min((k + 1) * half, tf)
        rhs: Callable[..., np.ndarray] = reference_rhs
        if reference is PAPER:

            def paper_half(t, yv, _first=k % 2 == 0):
                return paper_rhs(t, yv, p.k_u, p.k_v, p.M, p.T, _first)

            rhs = paper_half

        kw: dict[str, Any] = dict(jac=jac) if implicit else {}
        sol = solve_ivp(
            rhs, (t0, t1), y, method=method, rtol=rtol, atol=atol, events=event, dense_output=False, **kw
        )
        if sol.status == -1:
            raise RuntimeError(f"solve_ivp({method}) failed at t={sol.t[-1]:.6g}: {sol.message}")
        if sol.status == 1 and len(sol.t_events[0]):  # solve_ivp: 1 = a terminal event
            return float(sol.t_events[0][0]), np.asarray(sol.y_events[0][0], dtype=np.float64)
        y = np.asarray(sol.y[:, -1], dtype=np.float64)
        if not np.all(np.isfinite(y)):
            raise RuntimeError(f"solve_ivp({method}): non-finite state at t={t1:.6g}")
        t0 = t1
    return None, y


# ---- diffrax ---------------------------------------------------------------------------------------


def _bucket(n: int) -> int:
    # one compiled solve serves every run with up to 1024 kinks before tf (tf <= 512 T)
    return 1 << max(10, int(math.ceil(math.log2(max(n, 1)))))


@functools.lru_cache(maxsize=32)
def _diffrax_solver(
    reference: Reference, solver: str, rtol: float, atol: float, max_steps: int, n_jumps: int
):
    import diffrax
    import jax
    import jax.numpy as jnp
    import optimistix as optx

    f = _jax_rhs_fn(reference)
    term = diffrax.ODETerm(f)
    if solver == "tsit5":
        slv, pid = diffrax.Tsit5(), dict()
    elif solver == "dopri8":
        slv, pid = diffrax.Dopri8(), dict()
    else:
        slv, pid = diffrax.Kvaerno5(), dict(pcoeff=0.3, icoeff=0.4)

    def cond_fn(t, y, args, **kwargs):
        return jnp.sum(y * y) - args.eps * args.eps

    event = diffrax.Event(cond_fn, root_finder=optx.Newton(rtol=1e-12, atol=1e-12), direction=False)

    def solve(y0, p, tf, jump_ts):
        # diffrax 0.6 takes jump_ts here; 0.7 still does, returning ClipStepSizeController(PIDController)
        ctrl = diffrax.PIDController(rtol=rtol, atol=atol, jump_ts=jump_ts, **pid)  # pyright: ignore[reportCallIssue]
        sol = diffrax.diffeqsolve(
            term,
            slv,
            0.0,
            tf,
            None,
            y0,
            args=p,
            saveat=diffrax.SaveAt(t1=True),
            stepsize_controller=ctrl,
            event=event,
            max_steps=max_steps,
            throw=False,
        )
        hit = sol.result == diffrax.RESULTS.event_occurred
        ok = (sol.result == diffrax.RESULTS.successful) | hit
        assert sol.ts is not None and sol.ys is not None  # SaveAt(t1=True)
        return sol.ts[0], sol.ys[0], hit, ok, sol.stats["num_steps"]

    return jax.jit(solve)


def diffrax_hitting_time(
    x0,
    params: Params,
    reference: Reference = PAPER,
    tf: float = TF,
    solver: str = "tsit5",
    rtol: float = 1e-10,
    atol: float = 1e-12,
    max_steps: int = 1_000_000,
):
    """First time |x^(t)| = eps of the tracking closed loop from x0, with diffrax.

    ``solver``: "tsit5" (explicit), "kvaerno5" (implicit, for stiff cases) or "dopri8".
    The kinks of the reference at multiples of T/2 are passed as jump_ts. Returns
    ``(t_hit, state_at_hit)``, or ``(None, state_at_tf)`` if the ball is not reached by tf.
    Raises RuntimeError if the solve fails (e.g. max_steps reached).
    """
    import jax.numpy as jnp

    if solver not in DIFFRAX_SOLVERS:
        raise ValueError(f"solver: must be one of {', '.join(DIFFRAX_SOLVERS)}, got {solver!r}")
    p = _checks.params(params, scalar=True)
    y0 = _checks.initial_state(x0, "one", name="x0")
    tf = float(tf)
    if float(y0 @ y0) < p.eps * p.eps:
        return 0.0, y0
    half = 0.5 * p.T
    n = int(math.floor(tf / half + 1e-12))
    jumps = half * np.arange(1, n + 1, dtype=np.float64)
    jumps = jumps[jumps < tf]
    nb = _bucket(len(jumps) + 1)
    # pad with times past the horizon (never reached) so the jitted solve sees one shape per bucket
    jumps = np.concatenate([jumps, tf + 1.0 + np.arange(nb - len(jumps), dtype=np.float64)])
    fn = _diffrax_solver(reference, solver, float(rtol), float(atol), int(max_steps), nb)
    t, y, hit, ok, nsteps = fn(
        jnp.asarray(y0), Params(*(jnp.asarray(v) for v in p)), jnp.asarray(tf), jnp.asarray(jumps)
    )
    y = np.asarray(y, dtype=np.float64)
    if not bool(ok):
        raise RuntimeError(f"diffrax {solver} solve failed (after {int(nsteps)} steps, t={float(t):.6g})")
    if bool(hit):
        return float(t), y
    return None, y
