"""A state that overflows is FAILED: never converged, never a number where none exists."""

from __future__ import annotations

import numpy as np
import pytest

import rsjax


@pytest.mark.parametrize(
    "x0, dtype",
    [
        ((1e200, 0.0, 0.0, 0.0, 1.0), "float64"),
        ((1e30, 0.0, 0.0, 0.0, 1.0), "float32"),
        ((1e20, 1e20, 0.0, 0.0, 1.0), "float32"),
    ],
)
def test_an_overflowing_state_fails(x0, dtype):
    with np.errstate(all="ignore"):
        sol = rsjax.simulate(x0, tf=20.0, options=rsjax.Options(dtype=dtype))
    assert sol.status == rsjax.Status.FAILED and not sol.success
    assert np.isnan(sol.hitting_time) and np.isnan(sol.entry_margin)
    assert not sol.near_miss
    s = sol.summary()
    assert s["failed"] == 1 and s["hitting_time_max"] == float("inf") and s["hitting_time_mean"] is None
