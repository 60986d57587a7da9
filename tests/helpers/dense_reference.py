"""The dense reference of tests/engine/test_dips.py (stored through tests/helpers/oracles.py): where the
engine's grid-point test could miss a dip into the ball, an independent walk finds every local
minimum of |x^| and the first entry, its dip and its exit.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, cast

import numpy as np

#
# scipy's LSODA at rtol 1e-10, atol 1e-12 on the paper's equations (rsjax._oracles.paper_rhs, an
# independent numpy transcription), one half period [kT/2, (k+1)T/2] at a time (the reference
# (5)-(8) has kinks there). solve_ivp detects events only at its own step ends, so a dip could
# hide between them; here every local minimum of |x^|^2 is also found (a sign change of
# d|x^|^2/dt between step ends, refined on the dense output), a minimum below eps counts as an
# entry, and every half period that comes within 1% of eps is solved again with max_step = 1e-3.
# The event is not terminal: the dip's minimum, its exit and the grid point after it are needed
# too, so the walk stops once the entering dip has been seen out.

REF_RTOL, REF_ATOL = 1e-10, 1e-12
FAR_STEP = 0.02  # LSODA's own steps are <= 0.022 s here: no two extrema of |x^| fit in one
NEAR_STEP = 1e-3  # max_step where |x^| comes within NEAR of eps
NEAR = 1e-2
DIPS_TF = 300.0
DIPS_GRID_DTS = (0.05, 0.1, 0.01)  # the steps whose grid points around the entry test_dips reads


@dataclasses.dataclass
class Ref:
    """One trajectory of the tracking closed loop (1) + (13)-(14), walked up to its first entry
    into the ball and the end of the entering dip. A stored one has no dense output: ``norms``
    holds |x^| at the grid points test_dips reads."""

    eps: float
    t_hit: float | None  # first instant with |x^| = eps, downwards (None: not by tf)
    minima: list  # (t, |x^|) of every interior local minimum walked over
    segs: list  # (t0, t1, dense output) per half period
    dip: tuple | None = None  # (t, |x^|): the entering dip's minimum
    t_exit: float | None = None  # where that dip leaves the ball again
    norms: dict = dataclasses.field(default_factory=dict)  # repr(t) -> |x^(t)|

    def norm(self, t: float) -> float:
        for a, b, s in self.segs:
            if a - 1e-12 <= t <= b + 1e-12:
                return float(np.linalg.norm(s(t)))
        if repr(float(t)) in self.norms:
            return self.norms[repr(float(t))]
        raise ValueError(f"t={t} was not integrated (nor stored)")

    @property
    def prior(self) -> list:
        return [m for t, m in self.minima if self.t_hit is None or t < self.t_hit]

    @property
    def entry_margin(self) -> float:
        assert self.dip is not None, "no entering dip"
        return 1.0 - self.dip[1] / self.eps

    @property
    def prior_margin(self) -> float:
        return min(self.prior) / self.eps - 1.0 if self.prior else math.inf

    def to_json(self, T: float) -> dict:
        """The fields, and |x^| at both grid points of the step holding t_hit for each step in
        DIPS_GRID_DTS (what between_grid_points and the tests read)."""
        from helpers.oracles import plain  # the stored form, as every oracle's (oracles imports this module)

        norms = {}
        if self.t_hit is not None:
            for dt in DIPS_GRID_DTS:
                for t in coarse_step(self.t_hit, dt, T):
                    try:
                        norms[repr(float(t))] = self.norm(t)
                    except ValueError:  # past the end of the walk
                        pass
        return plain(
            dict(
                eps=self.eps,
                t_hit=self.t_hit,
                minima=self.minima,
                dip=self.dip,
                t_exit=self.t_exit,
                norms=norms,
            )
        )

    @classmethod
    def from_json(cls, d: dict) -> Ref:
        return cls(
            d["eps"],
            d["t_hit"],
            [tuple(m) for m in d["minima"]],
            [],
            None if d["dip"] is None else tuple(d["dip"]),
            d["t_exit"],
            dict(d["norms"]),
        )


def coarse_step(t: float, dt: float, T: float = 6.0) -> tuple[float, float]:
    """The grid step [k h, (k+1) h] of a run at dt that contains t (h = T / n_p, as simulate)."""
    from rsjax._params import steps_per_period

    h = T / steps_per_period(T, dt)
    k = math.floor(t / h)
    return k * h, (k + 1) * h


def _half_period(y0, t0, t1, p, first: bool, max_step: float, events: bool):
    from scipy.integrate import solve_ivp
    from scipy.optimize import minimize_scalar

    from rsjax._oracles import paper_rhs

    eps2 = p.eps * p.eps

    def rhs(t, y):
        return paper_rhs(t, y, p.k_u, p.k_v, p.M, p.T, first)

    def event(t, y):
        return float(y @ y) - eps2

    event.direction = -1
    s = solve_ivp(
        rhs,
        (t0, t1),
        y0,
        method="LSODA",
        rtol=REF_RTOL,
        atol=REF_ATOL,
        max_step=max_step,
        dense_output=True,
        events=event if events else None,
    )
    if s.status != 0:
        raise RuntimeError(f"LSODA failed at t={s.t[-1]:.6g}: {s.message}")
    ts, ys = s.t, s.y.T
    g = np.einsum("ij,ij->i", ys, ys) - eps2
    dg = np.array([2.0 * (y @ rhs(t, y)) for t, y in zip(ts, ys)])

    def n2(t):
        y = s.sol(t)
        return float(y @ y)

    mins = []
    for i in np.flatnonzero((dg[:-1] < 0) & (dg[1:] >= 0)):
        r: Any = minimize_scalar(n2, bounds=(ts[i], ts[i + 1]), method="bounded", options=dict(xatol=1e-13))
        mins.append((float(r.x), math.sqrt(r.fun)))
    return s, ts, g, mins


def dense_reference(x0, p, tf: float, near: float = NEAR) -> Ref:
    """Walk the half periods of [0, tf] to the first entry into the ball and the end of its dip.

    ``near``: half periods whose |x^| comes within this relative distance of eps are solved with
    max_step = NEAR_STEP (``near=inf``: all of them)."""
    from scipy.optimize import brentq

    import rsjax

    p = rsjax.Params(*(float(v) for v in p))
    eps = p.eps
    y = np.asarray(x0, dtype=np.float64)
    half = 0.5 * p.T
    ref = Ref(eps, None, [], [])
    k = 0
    while k * half < tf - 1e-12:
        t0, t1 = k * half, min((k + 1) * half, tf)
        first = k % 2 == 0
        # a first pass on LSODA's own steps; where |x^| (at a step end or a local minimum) comes
        # within `near` of eps, the half period is solved again with max_step and the event
        s, ts, g, mins = _half_period(y, t0, t1, p, first, FAR_STEP, events=False)
        lowest = min([m for _, m in mins] + [math.sqrt(max(v + eps * eps, 0.0)) for v in g])
        if lowest < eps * (1.0 + near):
            s, ts, g, mins = _half_period(y, t0, t1, p, first, NEAR_STEP, events=True)
        ref.segs.append((t0, t1, s.sol))
        ref.minima += mins

        def gf(t, _s=s):
            v = _s.sol(t)
            return float(v @ v) - eps * eps

        if ref.t_hit is None:
            cand = list(s.t_events[0][:1]) if s.t_events else []  # seen at the step ends
            for tm, m in mins:  # a dip that starts and ends inside one step
                if m < eps:
                    j = int(np.searchsorted(ts, tm)) - 1
                    if g[j] > 0:
                        cand.append(brentq(gf, ts[j], tm, xtol=1e-14))
                    break
            if cand:
                ref.t_hit = float(min(cand))
        if ref.t_hit is not None and ref.dip is None:
            after = [mm for mm in mins if mm[0] > ref.t_hit]
            if after:
                ref.dip = after[0]
        if ref.dip is not None and ref.t_exit is None and ref.dip[1] < eps:
            up = [j for j in np.flatnonzero(ts > ref.dip[0]) if g[j] > 0]
            if up:  # (the dip's minimum may lie in the previous half period)
                ref.t_exit = cast(float, brentq(gf, max(ref.dip[0], t0), ts[up[0]], xtol=1e-14))
        y = s.y[:, -1]
        k += 1
        if ref.t_exit is not None:
            break
    return ref
