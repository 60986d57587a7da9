"""Minimal reproducers of defects of simulate(tol=)'s adaptive path found by tests/engine/test_adaptive.py.
Each test fails until the engine is fixed (no xfail: a fixed defect turns them green).

1. The entry is located past the crossing. At tol = 1e-8 an unflagged hitting time is up to 1.5e-8
   s late against the dense reference (DOP853 rtol 1e-12, which LSODA rtol 1e-11 confirms to
   1e-11 s), and at tol 1e-9 and 1e-10 the error does not shrink with tol (6.7e-9, 1.5e-9 s on the
   lanes of tests/data/adaptive_lanes.json built on the first minima): all errors are >= 0 and the
   reported state at the hit lies inside the ball (|final_state| < eps by 4e-11..1.2e-9). The
   lateness implied by that, (eps - |x(t_hit)|) / |d|x^|/dt|, accounts for the error (1.04e-8 of
   1.55e-8 s on the lane below). The likely cause: rsjax._engine._adaptive_lane.first_root
   bisects the step's Hermite BISECT = 20 times and returns the upper end, so the root is taken up
   to 2^-20 of the step late (a step of 0.02 s: 2e-8 s), always late, where an entry is taken on
   a step it was not aimed at (th_r < AIM_FLOOR). The fine and the coarse run share this bias, so
   the certificate (their difference) does not see it.
2. A new batch size compiles. The adaptive kernel is reused (rsjax._engine.compiles() stays put),
   but rsjax._engine._adaptive.initial evaluates the reference's shape and al.next_break with jax
   ops on host arrays of the batch's length: each new length compiles 11 small XLA programs
   (sin, cos, floor, where, ...), 0.4 s on a call that takes 0.015 s warm.
"""

from __future__ import annotations

import json

import helpers
import numpy as np
from helpers import CompileCounter

import rsjax

DATA = helpers.DATA / "adaptive_lanes.json"


def _lane(ic, minimum, kind, margin):
    lanes = json.loads(DATA.read_text())["lanes"]
    return next(
        d for d in lanes if (d["ic"], d["minimum"], d["kind"], d["margin"]) == (ic, minimum, kind, margin)
    )


def test_entry_is_not_located_late_at_fine_tol():
    """One shallow dip (IC 1, its 7th minimum near 21 s, entered by 1e-3 of eps): at tol 1e-8 and
    1e-10 the hitting time is unflagged and must be within tol of the reference; the engine's own
    state at the reported hit must not lie inside the ball by more than tol allows."""
    d = _lane(1, 7, "dip", 1e-3)
    t_ref = d["ref"]["t_hit"]
    for tol in (1e-8, 1e-10):
        sol = rsjax.simulate(np.array(d["x0"]), rsjax.params(eps=d["eps"]), tf=60.0, tol=tol)
        assert sol.status_names[()] == "converged"
        if bool(sol.near_miss):
            continue
        err = float(sol.hitting_time) - t_ref
        inside = d["eps"] - float(np.linalg.norm(sol.final_state))
        assert abs(err) <= tol, (
            f"tol={tol:g}: t={float(sol.hitting_time)!r} ref={t_ref!r} error {err:.3e} s, "
            + (f"state at the hit inside the ball by {inside:.3e}")
        )


def test_new_batch_size_compiles_nothing():
    """After one tol call, a call with another batch size (same kernel capacity) compiles nothing."""
    rsjax.simulate(rsjax.sample_ics(5, 1.0, 1, "sphere"), tol=1e-3, tf=10.0)
    with CompileCounter() as cc:
        rsjax.simulate(rsjax.sample_ics(6, 1.0, 2, "sphere"), tol=1e-3, tf=10.0)
    assert cc.n == 0, f"a new batch size compiled {cc.n} XLA programs: {cc.names}"
