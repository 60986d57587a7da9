"""The batched engine's own choices: its two compiled formulations (multi-output fusion, barriers),
shared against per-lane parameters, and the records switch. Each must give the same numbers."""

from __future__ import annotations

import functools

import numpy as np
import pytest
from helpers import sphere_ics

import rsjax
from rsjax import _engine
from rsjax._model import as_state, stiffness
from rsjax._params import steps_per_period

TF = 150.0


@pytest.fixture(scope="module")
def mixed():
    """Unit-sphere ICs plus radius-3 ones, whose first steps are stiff (so the
    gain-bounded substep path runs), simulated with the default (fused) engine."""
    x0 = np.concatenate([sphere_ics(12, 1), sphere_ics(4, 2, radius=3.0)])
    p = rsjax.params()
    return x0, p, rsjax.simulate(x0, p, tf=TF)


def _close(a, b):
    assert np.array_equal(a.status, b.status)
    conv = a.converged
    np.testing.assert_allclose(a.hitting_time[conv], b.hitting_time[conv], rtol=1e-11)
    np.testing.assert_allclose(a.final_state, b.final_state, rtol=1e-9, atol=1e-12)


def test_the_substep_path_runs(mixed):
    x0, p, sol = mixed
    # the radius-3 lanes start far outside the fast step's stability bound
    lam = max(float(stiffness(as_state(x), rsjax.PAPER(0.0, p.M, p.T), p.k_u, p.k_v, 0.0)) for x in x0[-4:])
    assert lam * float(p.T) / steps_per_period(float(p.T), 0.01) > 1.0
    assert sol.converged.sum() >= 4 and not sol.failed.any()


def test_barrier_formulation_gives_the_same_numbers(mixed, monkeypatch):
    x0, p, fused = mixed
    # the barrier kernels are compiled into a cache of their own, so the fused kernels this process
    # has compiled stay where they are for the tests after this one
    from rsjax._engine import _compile, _drive

    own = functools.lru_cache(maxsize=8)(_compile.build)
    monkeypatch.setattr(_drive, "kernel", own)
    monkeypatch.setattr(_compile, "multi_output_fusion", lambda: False)
    assert _engine.fusion_mode() == "barriers"
    plain = rsjax.simulate(x0, p, tf=TF)
    assert own.cache_info().misses >= 1  # it did compile the other formulation
    _close(fused, plain)
    np.testing.assert_allclose(fused.effort, plain.effort, rtol=1e-9)
    np.testing.assert_allclose(fused.peak_control, plain.peak_control, rtol=1e-12)


def test_shared_and_per_lane_parameters_agree(mixed):
    x0, p, shared = mixed
    # one extra lane with another k_u makes every parameter a per-lane array
    x1 = np.concatenate([x0, x0[:1]])
    k_u = np.concatenate([np.full(len(x0), float(p.k_u)), [2.0]])
    per_lane = rsjax.simulate(x1, p._replace(k_u=k_u), tf=TF)
    n = len(x0)
    for name in ("status", "hitting_time", "final_state", "effort", "peak_u", "peak_v", "max_norm"):
        a, b = getattr(shared, name), getattr(per_lane, name)[:n]
        if name == "status":
            assert np.array_equal(a, b)
        else:
            np.testing.assert_allclose(a, b, rtol=1e-11, atol=1e-13, err_msg=name)


def test_records_off_keeps_hitting_times_and_never_reports_the_rest(mixed):
    x0, p, full = mixed
    lean = rsjax.simulate(x0, p, tf=TF, options=rsjax.Options(records=False))
    _close(full, lean)
    for name in ("effort", "peak_u", "peak_v", "max_norm"):
        assert np.isnan(getattr(lean, name)).all(), name
    d = lean.to_dict()
    assert all(v is None for v in d["effort"]) and all(v is None for v in d["peak_u"])
    assert lean.config["records"] is False


def test_bad_records_option():
    with pytest.raises(ValueError, match="^records"):
        rsjax.Options(records="no")  # pyright: ignore[reportArgumentType]  (the check of a wrong type)
