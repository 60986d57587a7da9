"""The lean engine's promise (rsjax._engine._kernels, _schedule, _compile): a few small kernels, each
built once per configuration and size the first time some lane needs it, shared by every caller.
Compilations are counted (XLA backend compilations and the engine's own count), never timed."""

from __future__ import annotations

import numpy as np
from helpers import CompileCounter

import rsjax
from rsjax import _engine
from rsjax._engine._kernels import FAST_SIZES

LEAN = rsjax.Options(records=False)


def _no_compile(fn):
    before = _engine.compiles()
    with CompileCounter() as cc:
        out = fn()
    assert cc.n == 0 and _engine.compiles() == before, f"compiled: {cc.names}"
    return out


def test_new_ics_gains_horizon_and_batch_size_compile_nothing():
    # 17 lanes use the fast kernel's smallest size, a thousand a larger one: each is built once
    rsjax.simulate(rsjax.sample_ics(17, 1.0, 2, "sphere"), tf=150.0, options=LEAN)
    rsjax.simulate(rsjax.sample_ics(1024, 1.0, 0, "sphere"), tf=120.0, options=LEAN)
    # a batch of 1000 fresh initial conditions, other gains, another horizon: the same kernels
    sol = _no_compile(
        lambda: rsjax.simulate(
            rsjax.sample_ics(1000, 1.0, 7, "sphere"), rsjax.params(k_u=4.5, k_v=2.5), tf=90.0, options=LEAN
        )
    )
    assert sol.status.shape == (1000,) and sol.converged.any()
    # every batch shares the kernels' sizes: a few trajectories after a thousand build nothing
    _no_compile(lambda: rsjax.simulate(rsjax.sample_ics(17, 1.0, 2, "sphere"), tf=150.0, options=LEAN))


def test_each_fast_size_is_built_once_and_serves_every_batch_it_holds():
    """The fast kernel comes in a few sizes (lanes per device); each segment calls the smallest that
    holds the lanes still running. After the first call of each size, batches of any size between
    64 and 4096 lanes, with any parameter values, build nothing."""
    opts = rsjax.Options(records=False, record_periods=7)  # a configuration of this test's own
    x0 = rsjax.sample_ics(4096, 1.0, 21, "sphere")
    n_dev = rsjax.use_all_cores()
    small, mid = FAST_SIZES[0] * n_dev, FAST_SIZES[1] * n_dev
    before = len(_engine.built())
    for n in (small, mid, len(x0)):  # one call of each size first (a short horizon: all still run)
        rsjax.simulate(x0[:n], tf=12.0, options=opts)
    assert sorted(size for kind, size in _engine.built()[before:] if kind == "fast") == list(FAST_SIZES)
    for n, k_u in (
        (64, 1.1),
        (small - 1, 2.5),
        (small + 1, 1.5),
        (mid - 7, 3.0),
        (mid + 9, 1.3),
        (4096, 2.0),
    ):
        sol = _no_compile(
            lambda n=n, k_u=k_u: rsjax.simulate(x0[:n], rsjax.params(k_u=k_u), tf=12.0, options=opts)
        )
        assert sol.status.shape == (n,)


def test_a_small_batch_gives_the_bits_of_its_lanes_in_a_large_one():
    """Lanes stepped by the smallest fast kernel (one small block per device) and by the largest
    (blocks of Options.block, many per device) get the same bits: every result of a lane is its
    own, whatever the kernel's size or block."""
    x0 = rsjax.sample_ics(2048, 1.0, 5, "sphere")
    p = rsjax.params(k_u=np.linspace(1.0, 4.0, 2048))
    opts = rsjax.Options(record_periods=40)
    whole = rsjax.simulate(x0, p, tf=240.0, options=opts)
    sel = np.arange(3, 2048, 29)  # 71 lanes from all over the large batch
    part = rsjax.simulate(x0[sel], rsjax.params(k_u=np.asarray(p.k_u)[sel]), tf=240.0, options=opts)
    assert whole.converged[sel].any() and not whole.converged[sel].all()
    for name in (
        "status",
        "hitting_time",
        "final_state",
        "period_norms",
        "entry_margin",
        "prior_margin",
        "near_miss",
        "max_norm",
        "peak_u",
        "peak_v",
        "effort",
    ):
        np.testing.assert_array_equal(getattr(part, name), getattr(whole, name)[sel], err_msg=name)


def test_fresh_tol_batches_compile_nothing():
    def tol_run(seed):
        return rsjax.simulate(rsjax.sample_ics(1024, 1.0, seed, "sphere"), tf=100.0, tol=1e-3, options=LEAN)

    tol_run(10)
    # the fast kernel's smallest size, which a refinement of a few lanes uses: built once
    rsjax.simulate(rsjax.sample_ics(17, 1.0, 10, "sphere"), tf=100.0, tol=1e-3, options=LEAN)
    for seed in (11, 12, 13):
        sol = _no_compile(lambda seed=seed: tol_run(seed))
        assert sol.config["tol"] == 1e-3


def test_a_batch_far_from_the_ball_builds_only_the_fast_kernel():
    # a configuration of its own (float32, records off, scalars): nothing else in the suite built it
    opts = rsjax.Options(records=False, dtype="float32", record_periods=3)
    before = len(_engine.built())
    sol = rsjax.simulate(
        rsjax.sample_ics(64, 1.0, 3, "sphere"), rsjax.params(eps=1e-6), tf=30.0, options=opts
    )
    assert not sol.converged.any() and not sol.failed.any()
    assert [kind for kind, _ in _engine.built()[before:]] == ["fast"]


def test_stiff_lanes_build_the_stiff_kernel_and_agree_with_the_careful_one():
    """Radius-5 lanes at k_v = 20 start far past the fast step's bound: the careful kernel hands the
    lanes that need W steps to the stiff kernel, whose other lanes' bits are the careful kernel's."""
    x0 = rsjax.sample_ics(8, 5.0, 4, "sphere")
    p = rsjax.params(k_v=20.0)
    opts = rsjax.Options(record_periods=4)
    before = len(_engine.built())
    sol = rsjax.simulate(x0, p, tf=60.0, options=opts)
    kinds = {kind for kind, _ in _engine.built()[before:]}
    assert {"fast", "careful", "stiff"} <= kinds, kinds
    assert not sol.failed.any()
    # each lane alone gets the same bits as in the batch (its routing is its own)
    for i in (0, 5):
        one = rsjax.simulate(x0[i], p, tf=60.0, options=opts)
        assert one.status == sol.status[i]
        np.testing.assert_array_equal(one.final_state, sol.final_state[i])
