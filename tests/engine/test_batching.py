"""The batching layer: a trajectory's result does not depend on the batch it ran in (its size, its
padding, its split into device calls), so executors and callers never pad by hand."""

from __future__ import annotations

import numpy as np
import pytest

import rsjax
from rsjax import _simulate

FIELDS = ("hitting_time", "status", "final_state", "effort", "entry_margin", "prior_margin", "period_norms")


def _same(a, b, idx=slice(None)):
    for k in FIELDS:
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k)[idx], err_msg=k)


@pytest.fixture(scope="module")
def batch():
    x0 = rsjax.sample_ics(21, 1.0, 5, "sphere")
    p = rsjax.params(M=np.linspace(1.2, 1.8, 21))
    opts = rsjax.Options(share_params=False)
    return x0, p, opts, rsjax.simulate(x0, p, tf=150.0, options=opts)


@pytest.mark.parametrize("sel", [slice(0, 1), slice(3, 10), slice(4, 21, 3)])
def test_any_sub_batch_gives_the_same_bits(batch, sel):
    """One lane, an odd count, a strided pick: each on every device, padded by the engine."""
    x0, p, opts, whole = batch
    sub = rsjax.simulate(x0[sel], rsjax.params(M=np.asarray(p.M)[sel]), tf=150.0, options=opts)
    _same(sub, whole, sel)


def test_batches_of_any_size_reuse_one_compiled_engine_and_change_no_bits(batch):
    from rsjax import _engine

    x0, p, opts, whole = batch
    before = _engine.compiles()
    a = rsjax.simulate(x0[:5], rsjax.params(M=np.asarray(p.M)[:5]), tf=150.0, options=opts)
    mid = _engine.compiles()
    b = rsjax.simulate(x0[5:18], rsjax.params(M=np.asarray(p.M)[5:18]), tf=150.0, options=opts)
    assert _engine.compiles() == mid <= before + 1  # the second size reused the first's program
    _same(a, whole, slice(0, 5))
    _same(b, whole, slice(5, 18))


def test_a_large_batch_split_into_device_calls_gives_the_same_bits(batch, monkeypatch):
    x0, p, opts, whole = batch
    monkeypatch.setattr(_simulate, "PIECE", 8)
    split = rsjax.simulate(x0, p, tf=150.0, options=opts, progress=True)
    _same(split, whole)


def test_split_batches_keep_the_whole_batch_parameter_path(monkeypatch):
    """A piece whose trajectories happen to share parameters must not switch to the scalar path
    (which agrees only to round-off) when the whole batch does not share them."""
    x0 = rsjax.sample_ics(16, 1.0, 2, "sphere")
    p = rsjax.params(k_u=np.r_[np.full(8, 3.0), np.full(8, 2.5)])
    whole = rsjax.simulate(x0, p, tf=150.0)
    monkeypatch.setattr(_simulate, "PIECE", 8)
    _same(rsjax.simulate(x0, p, tf=150.0), whole)
