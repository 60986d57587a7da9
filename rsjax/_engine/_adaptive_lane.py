"""The adaptive path for ONE trajectory: one attempted step of an embedded pair (rsjax._engine._pairs)
with its PI step-size control, the reference's breakpoints, and the events of the eps-ball found by
stepping onto them. Vmapped in one place (rsjax._engine._adaptive).

Each trajectory ("lane") has its own time and step. A step never crosses a breakpoint of the
reference (the paper's pair has kinks at multiples of T/2, where a pair loses its order): it is cut
to end on it. After each accepted step the cubic Hermite of g = |x^|^2 through the step's ends
(their slopes are the step's first and last stages, so it costs no evaluation) tells whether the
step holds an entry into the ball or a minimum of |x^| within WINDOW of eps. If it does, the step
is not taken: the next attempt goes from the same point to the Hermite's estimate of the event, so
the event's time and |x^| there are those of an integrated step, as accurate as every other step,
not those of an interpolant. An entry is then taken at the root of the (now short) step's Hermite,
and the lane goes on under the tracking law in DEPTH mode to measure how far below eps the
entering dip went (the regulator itself switches off at the entry; the depth says how fragile the
hitting time is). What the steps' own error estimates cannot tell, the global error, is the
certificate's business (rsjax._engine._certify).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from .._laws import tracking_law
from .._model import State, lyapunov, norm2, vector_field
from .._reference import Reference, scale
from .._status import Status
from .._steppers import _combine
from .._types import Real
from ._adaptive_events import Events, _entry, _events, ref_at
from ._layout import field
from ._pairs import Pair

# lane modes (bit flags, int32): the attempt goes to the estimated minimum or entry of the step that
# found it; DEPTH: the lane entered and is measuring the entering dip's lowest point
AIM_MIN, AIM_HIT, DEPTH = 1, 2, 4
# the longest step, as a fraction of T: the reference's shape is resolved, and a kernel call of
# n attempts crosses at most n * H_MAX + 1 period boundaries (rsjax._engine._adaptive.PERIOD_SLOTS)
H_MAX = 1.0 / 16.0
# within NEAR eps of the origin the longest step is H_NEAR T: the events' Hermite stays close
NEAR, H_NEAR = 2.0, 1.0 / 64.0
# the PI controller of Hairer, Norsett and Wanner (II.4, DOPRI5's): h_new = h * SAFETY_FAC *
# err^-alpha * err_prev^beta, clipped to [FAC_MIN, FAC_MAX] (FAC_MAX 1 right after a rejection)
PI_BETA = 0.04
LOG_ERR_FLOOR = -9.210340371976182  # log(1e-4): the memory of a tiny error is held at 1e-4
SAFETY_FAC = 0.9
FAC_MIN, FAC_MAX = 0.2, 10.0
# a step below this fraction of T is a failure (no progress)
H_MIN = 1e-12


def _x0(st):
    return st.x0


def _status0(st):
    return np.where(st.inside, Status.CONVERGED, Status.RUNNING)


class Lane(NamedTuple):
    """What one lane carries from attempt to attempt: each field with its kind and initial value
    (rsjax._engine._layout.Field; the run's start gives h, h_ctrl, u, v and t_brk)."""

    t: Real = field("f")
    h: Real = field("f")  # the next attempt's step (an aimed one where mode has AIM_*)
    h_ctrl: Real = field("f")  # the controller's step, resumed after an aimed one
    s: State = field("state", _x0)
    u: Real = field("f")  # the controls at (t, s): the pair's first stage (its last, a step before)
    v: Real = field("f")
    t_brk: Real = field("f")  # the next breakpoint of the reference
    sn: Real = field("f")  # sin and cos of 4 pi t / T (a harmonic reference's oscillator; reset at breaks)
    cs: Real = field("f", 1.0)
    first: Real = field("i32", 1)  # 1 in the first half of a period (a harmonic reference's channel)
    lerr_prev: Real = field("f", LOG_ERR_FLOOR)  # log of the last accepted step's error norm (PI memory)
    prior: Real = field("f", np.inf)  # the lowest minimum of |x^|^2 within WINDOW of eps, outside
    hit_t: Real = field("f")  # the entry (or failure) time
    s_hit: State = field("state", _x0)  # the state at the entry
    depth: Real = field(
        "f", lambda st: np.where(st.inside, st.n2, np.nan)
    )  # the entering dip's lowest |x^|^2
    h_big: Real = field("f")  # the largest accepted step
    n2max: Real = field("f", lambda st: st.n2)
    peak_u: Real = field("f")
    peak_v: Real = field("f")
    effort: Real = field("f")
    slots: tuple[Real, ...] = field("slots")  # |x^(kT)| of the period boundaries met in this call
    status: Real = field("i8", _status0)  # Status (RUNNING through DEPTH mode)
    mode: Real = field("i32", 0)  # bit flags
    n_acc: Real = field("i32", 0)  # accepted steps
    n_rej: Real = field("i32", 0)  # rejected attempts (error, or aimed at an event)
    n_per: Real = field("i32", 0)  # period boundaries met so far
    n_per0: Real = field("i32", 0)  # n_per when this call began (slot j is boundary n_per0 + j)


class Const(NamedTuple):
    """What one lane keeps constant (every field a float of the run's dtype, given by the run)."""

    k_u: Real = field("f")
    k_v: Real = field("f")
    M: Real = field("f")
    T: Real = field("f")
    eps2: Real = field("f")
    tf: Real = field("f")
    atol: Real = field("f")
    rtol: Real = field("f")
    vmax: Real = field("f")  # V above this is a divergence
    hcap: Real = field("f")  # the longest step, as a fraction of T (H_MAX, or less: _certify)


def next_break(breaks: tuple, t, T):
    """The first breakpoint of the reference after t (phases ``breaks`` in [0, 1), 0 included),
    at least 1e-9 T after it: t/T rounds, and a break found again at t would hold the lane there."""
    base = jnp.floor(t / T)
    nxt = jnp.full_like(t, jnp.inf)
    for k in (-1.0, 0.0, 1.0, 2.0):
        for b in breaks:
            cand = (base + k + b) * T
            nxt = jnp.where((cand > t + 1e-9 * T) & (cand < nxt), cand, nxt)
    return nxt


def _where(m, a, b):
    return type(a)(*(jnp.where(m, x, y) for x, y in zip(a, b)))


class Stages(NamedTuple):
    """One attempted step's stages: their slopes (ks), the oscillator's (ko), the controls (us, vs),
    the end state s1 and oscillator (sn1, cs1), and the reference at the end."""

    ks: list
    ko: list
    us: list
    vs: list
    s1: State
    sn1: Real
    cs1: Real
    r_end: Real


def _stages(pair: Pair, ref: Reference, lane: Lane, c: Const, h) -> Stages:
    s, harmonic = lane.s, ref.harmonic
    w = 4.0 * jnp.pi / c.T
    first = lane.first != 0
    ks = [vector_field(s, lane.u, lane.v)]
    ko = [(w * lane.cs, -w * lane.sn)]  # the oscillator's slopes
    us, vs = [lane.u], [lane.v]
    r_end = None
    for q in range(1, len(pair.c)):
        sq = _combine(s, h, pair.a[q], ks)
        if harmonic is not None:
            snq = lane.sn + h * sum(a * k[0] for a, k in zip(pair.a[q], ko) if a != 0.0)
            csq = lane.cs + h * sum(a * k[1] for a, k in zip(pair.a[q], ko) if a != 0.0)
            ko.append((w * csq, -w * snq))
            rq = scale(harmonic(snq, csq, first), c.M, c.T)
        else:
            rq = ref_at(ref, lane.t + pair.c[q] * h, c)
        uq, vq = tracking_law(sq, rq, c.k_u, c.k_v)
        ks.append(vector_field(sq, uq, vq))
        us.append(uq)
        vs.append(vq)
        r_end = rq
    s1 = _combine(s, h, pair.b, ks)  # equal to the last stage's state for an FSAL pair
    if harmonic is not None:
        sn1 = lane.sn + h * sum(b * k[0] for b, k in zip(pair.b, ko) if b != 0.0)
        cs1 = lane.cs + h * sum(b * k[1] for b, k in zip(pair.b, ko) if b != 0.0)
    else:
        sn1, cs1 = lane.sn, lane.cs
    return Stages(ks, ko, us, vs, s1, sn1, cs1, r_end)


def _error2(pair: Pair, harm: bool, lane: Lane, c: Const, st: Stages, h):
    """The squared error norm of the step (one log below, no root)."""
    sc = [c.atol + c.rtol * jnp.maximum(jnp.abs(a), jnp.abs(b)) for a, b in zip(lane.s, st.s1)]
    slopes = [[k[i] for k in st.ks] for i in range(5)]
    if harm:
        # the oscillator's error counts like the state's (its size is 1)
        slopes += [[k[0] for k in st.ko], [k[1] for k in st.ko]]
        sc += [c.atol + c.rtol] * 2

    def sq_norm(weights):
        return sum(
            (h * sum(w_ * k for w_, k in zip(weights, ki) if w_ != 0.0) / si) ** 2
            for ki, si in zip(slopes, sc)
        )

    sq_err = sq_norm(pair.e)
    if pair.e3 is not None:  # Hairer's combined estimate (DOP853)
        sq_err = sq_err * sq_err / jnp.maximum(sq_err + 0.01 * sq_norm(pair.e3), 1e-300)
    return sq_err / len(slopes)


def _controller(pair: Pair, lane: Lane, err2, finite, ok, h, cap):
    """(log of the error norm, the next step) from the PI controller."""
    alpha = 1.0 / (pair.est_order + 1) - 0.75 * PI_BETA
    lerr = 0.5 * jnp.log(jnp.clip(jnp.where(finite, err2, 1e20), 1e-20, 1e20))
    fac = SAFETY_FAC * jnp.exp(-alpha * lerr + PI_BETA * lane.lerr_prev)
    h_next = h * jnp.clip(fac, FAC_MIN, jnp.where(ok, FAC_MAX, 1.0))
    return lerr, jnp.minimum(h_next, cap)


def _records(pair: Pair, lane: Lane, st: Stages, h, rec, frac, g1):
    """(n2max, peak_u, peak_v, effort) after an accepted step (``rec``; ``frac`` of it taken)."""
    big_u = functools.reduce(jnp.maximum, [jnp.abs(x) for x in st.us])
    big_v = functools.reduce(jnp.maximum, [jnp.abs(x) for x in st.vs])
    d_eff = h * sum(b * (x * x + y * y) for b, x, y in zip(pair.b, st.us, st.vs) if b != 0.0)
    return (
        jnp.where(rec, jnp.maximum(lane.n2max, g1), lane.n2max),
        jnp.where(rec, jnp.maximum(lane.peak_u, big_u), lane.peak_u),
        jnp.where(rec, jnp.maximum(lane.peak_v, big_v), lane.peak_v),
        jnp.where(rec, lane.effort + frac * d_eff, lane.effort),
    )


def _step_of(lane: Lane, c: Const, run, depth_mode):
    """The attempt's step: the lane's, cut to the next breakpoint and (out of DEPTH mode, which
    measures a dip that began before the horizon) to the horizon, and near the ball to H_NEAR."""
    to_brk = lane.t_brk - lane.t
    room = jnp.where(depth_mode, to_brk, jnp.minimum(to_brk, c.tf - lane.t))
    # near the ball the step is bounded further: the cubic Hermite that finds the events must be
    # close on the steps it searches
    near = norm2(lane.s) < (NEAR * NEAR) * c.eps2
    cap = c.hcap * c.T
    h = jnp.minimum(jnp.minimum(lane.h, room), jnp.where(near, (H_NEAR / H_MAX) * cap, jnp.inf))
    return jnp.where(run, h, jnp.maximum(h, 1e-3 * c.T)), cap  # idle lanes step harmlessly


def attempt(pair: Pair, ref: Reference, breaks: tuple, records: bool, lane: Lane, c: Const) -> Lane:
    """One attempted step of the lane (a lane that is not running comes back unchanged)."""
    depth_mode = (lane.mode & DEPTH) != 0
    run = (lane.status == Status.RUNNING) & (depth_mode | (lane.t < c.tf))
    h, cap = _step_of(lane, c, run, depth_mode)
    st = _stages(pair, ref, lane, c, h)
    err2 = _error2(pair, ref.harmonic is not None, lane, c, st, h)
    finite = jnp.isfinite(err2) & jnp.isfinite(norm2(st.s1))
    ok = finite & (err2 <= 1.0)
    lerr, h_next = _controller(pair, lane, err2, finite, ok, h, cap)
    ev = _events(lane, c, st, h, cap, run & ok, depth_mode)
    # V (Section II) never rises along the exact solution: far above V(0) is a divergence
    diverged = run & ok & (lyapunov(st.s1, st.r_end) > c.vmax)
    fail = diverged | (run & ~ok & (h_next < H_MIN * c.T))
    accept = ev.accept & ~diverged
    hit_now = accept & ev.take_hit
    t1 = jnp.where(
        h >= lane.t_brk - lane.t, lane.t_brk, jnp.where(~depth_mode & (h >= c.tf - lane.t), c.tf, lane.t + h)
    )
    at_brk = accept & ~ev.take_hit & (t1 == lane.t_brk)
    return _commit(
        pair,
        breaks,
        records,
        lane,
        c,
        st,
        h,
        ev,
        (run, ok, fail, accept, hit_now, at_brk, depth_mode),
        t1,
        lerr,
        h_next,
        ref,
    )


def _mode(lane: Lane, ev: Events, run, hit_now):
    mode = jnp.where(ev.aim, lane.mode | jnp.where(ev.aim_hit, AIM_HIT, AIM_MIN), lane.mode)
    # an accepted step, or an aimed attempt refused for its error, drops the aim (the next accepted
    # step finds the event again)
    mode = jnp.where(run & ~ev.aim, mode & ~(AIM_HIT | AIM_MIN), mode)
    return jnp.where(hit_now, mode | DEPTH, mode)


def _next_step(lane: Lane, ev: Events, h, h_next, refused, accept):
    """(the next attempt's step, the controller's): the aimed one; after an aimed step, the
    controller's step from before it; otherwise the controller's."""
    aimed = (lane.mode & (AIM_HIT | AIM_MIN)) != 0
    h_aim = jnp.where(ev.aim_hit, ev.th_r, ev.thm) * h
    h_new = jnp.where(ev.aim, h_aim, jnp.where(accept & aimed, lane.h_ctrl, h_next))
    return h_new, jnp.where(ev.aim | (accept & ~aimed) | refused, h_next, lane.h_ctrl)


def _commit(pair, breaks, records, lane, c, st, h, ev, flags, t1, lerr, h_next, ref) -> Lane:
    """The lane after the attempt."""
    run, ok, fail, accept, hit_now, at_brk, depth_mode = flags
    mode = _mode(lane, ev, run, hit_now)
    t_hit = lane.t + ev.th_r * h
    # the lane goes on from the entry, in DEPTH mode, so the dip is measured from where it entered
    s_at, sn_at, cs_at, (u_at, v_at) = _entry(ref, lane, c, st, h, ev.th_r)
    g1 = norm2(st.s1)
    # DEPTH mode ends at the dip's measured lowest point, where it rises, or after T/2
    d_done = depth_mode & accept & (ev.exists_m | (ev.d1 >= 0.0) | (t1 > lane.hit_t + 0.5 * c.T))
    low = jnp.minimum(g1, jnp.where(ev.exists_m, ev.pm, jnp.inf))
    depth = jnp.where(hit_now, c.eps2, lane.depth)  # measured from the entry on, in DEPTH mode
    depth = jnp.where(depth_mode & accept, jnp.minimum(depth, low), depth)
    # an approach's lowest point, measured at an end of an accepted step
    prior = jnp.where(accept & ~depth_mode & ev.near_m, jnp.minimum(lane.prior, ev.pm), lane.prior)
    status = jnp.where(fail, jnp.int8(Status.FAILED), lane.status)
    status = jnp.where(d_done, jnp.int8(Status.CONVERGED), status)
    # the period boundaries (breakpoints at phase 0), in RUN mode
    per = at_brk & ~depth_mode & (jnp.abs(jnp.mod(t1 / c.T + 0.5, 1.0) - 0.5) < 1e-9)
    j = lane.n_per - lane.n_per0
    slots = tuple(jnp.where(per & (j == i), jnp.sqrt(g1), v) for i, v in enumerate(lane.slots))
    keep = ~accept
    if records:
        frac = jnp.where(hit_now, ev.th_r, 1.0)
        n2max, peak_u, peak_v, effort = _records(pair, lane, st, h, accept & ~depth_mode, frac, g1)
    else:
        n2max, peak_u, peak_v, effort = lane.n2max, lane.peak_u, lane.peak_v, lane.effort
    h_new, h_ctrl = _next_step(lane, ev, h, h_next, run & ~ok, accept)
    u1, v1 = st.us[-1], st.vs[-1]
    return Lane(
        t=jnp.where(hit_now, t_hit, jnp.where(accept, t1, lane.t)),
        h=jnp.where(run, h_new, lane.h),
        h_ctrl=jnp.where(run, h_ctrl, lane.h_ctrl),
        s=_where(hit_now, s_at, _where(keep, lane.s, st.s1)),
        u=jnp.where(hit_now, u_at, jnp.where(keep, lane.u, u1)),
        v=jnp.where(hit_now, v_at, jnp.where(keep, lane.v, v1)),
        t_brk=jnp.where(at_brk, next_break(breaks, t1, c.T), lane.t_brk),
        # at a break the oscillator is reset exactly and the channel switches
        sn=jnp.where(at_brk, 0.0, jnp.where(hit_now, sn_at, jnp.where(accept, st.sn1, lane.sn))),
        cs=jnp.where(at_brk, 1.0, jnp.where(hit_now, cs_at, jnp.where(accept, st.cs1, lane.cs))),
        first=jnp.where(at_brk, 1 - lane.first, lane.first),
        lerr_prev=jnp.where(accept, jnp.maximum(lerr, LOG_ERR_FLOOR), lane.lerr_prev),
        prior=prior,
        hit_t=jnp.where(hit_now, t_hit, jnp.where(fail, lane.t, lane.hit_t)),
        s_hit=_where(hit_now, s_at, lane.s_hit),
        depth=depth,
        h_big=jnp.where(accept, jnp.maximum(lane.h_big, h), lane.h_big),
        n2max=n2max,
        peak_u=peak_u,
        peak_v=peak_v,
        effort=effort,
        slots=slots,
        status=status,
        mode=mode,
        n_acc=lane.n_acc + accept.astype(jnp.int32),
        n_rej=lane.n_rej + (run & ~accept & ~fail).astype(jnp.int32),
        n_per=lane.n_per + per.astype(jnp.int32),
        n_per0=lane.n_per0,
    )
