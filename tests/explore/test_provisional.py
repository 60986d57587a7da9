"""The explorer answers first and refines after: a move's draws run in slices, the first 64 give
a provisional answer, drawn at once and marked so, and the full answer follows (the same numbers
as settle over all the draws); a newer move waits for one slice at most. Over a held-out tour of
the slider ranges (corners, the ends of eps and r, a count change), every move draws one
provisional and one full answer and compiles nothing once the explorer has built its kernels."""

from __future__ import annotations

import time

import numpy as np
import pytest
from helpers import CompileCounter

import rsjax
from rsjax._explore._answer import PROVISIONAL, Computer, slices
from rsjax._explore._settings import Settings

# not the shipped tour (rsjax._explore._tour): other corners and ends, a count change in the middle
HELD_OUT = (
    dict(k_u=0.5, k_v=10.0),
    dict(k_u=10.0, k_v=0.5),
    dict(eps=0.2, radius=0.1),
    dict(eps=0.01, radius=2.0),
    dict(count=1024),
    dict(k_u=10.0, k_v=10.0, M=3.0, T=2.0, eps=0.05, radius=1.0),
    dict(k_u=0.5, k_v=0.5, M=0.25, T=12.0),
    dict(k_u=3.0, k_v=4.0, M=1.5, T=6.0, count=256),
)


def test_slices_start_with_the_provisional_draws():
    assert slices(64) == [64]
    assert slices(256) == [64, 128, 64]
    assert slices(1024) == [64, 256, 256, 256, 128, 64]
    assert slices(100) == [64, 32, 4]
    for n in (64, 100, 256, 1024, 4096):
        assert sum(slices(n)) == n and max(slices(n)) <= 256


def test_the_provisional_answer_is_the_first_slice_and_the_full_one_settles():
    s = Settings(count=256).checked()
    comp = Computer(s)
    firsts = []
    try:
        full = comp(s, provisional=firsts.append)
        # a newer move after the first slice: the rest is not computed
        assert (
            comp(s.replace(k_u=3.5), superseded=lambda: bool(firsts[1:]), provisional=firsts.append) is None
        )
    finally:
        comp.close()
    first = firsts[0]
    assert full is not None  # the first move was not superseded
    assert first.provisional and not full.provisional
    assert first.settle.samples == PROVISIONAL and full.settle.samples == 256
    np.testing.assert_array_equal(first.settle.hitting_times, full.settle.hitting_times[:PROVISIONAL])
    ref = rsjax.settle(
        s.eps, s.radius, count=256, seed=s.seed, measure=s.measure, params=rsjax.params(*s.gains),
        tf=s.tf, dt=s.dt, verify=False,
    )  # fmt: skip
    np.testing.assert_array_equal(full.settle.hitting_times, ref.hitting_times)
    assert full.settle.T_estimate == ref.T_estimate and full.numbers()["q90"] == ref.quantiles["0.9"]["value"]
    assert len(firsts) == 2 and firsts[1].settings.k_u == 3.5


@pytest.fixture(scope="module")
def ex():
    e = rsjax.explore(count=256, landscape=None, background=False)
    yield e
    e.close()


def test_a_held_out_tour_answers_first_then_in_full_and_compiles_nothing(ex):
    drawn = []
    draw = ex.view.draw
    ex.view.draw = lambda ans, heat: (drawn.append(ans), draw(ans, heat))[1]
    states = []
    show = ex.view.show_state
    ex.view.show_state = lambda state, text, gen: (states.append((state, text)), show(state, text, gen))[1]
    rows = []
    with CompileCounter() as cc:
        for move in HELD_OUT:
            g, p, n = ex.generation, ex.provisionals, len(drawn)
            t0 = time.perf_counter()
            ex.set(**move)
            total = time.perf_counter() - t0
            assert ex.error is None, (move, ex.error)
            assert ex.generation == g + 1 and ex.provisionals == p + 1, move
            first, full = drawn[n:]
            assert first.provisional and not full.provisional
            assert first.settle.samples == PROVISIONAL and full.settle.samples == ex.settings.count
            np.testing.assert_array_equal(first.settle.hitting_times, full.settle.hitting_times[:PROVISIONAL])
            rows.append((move, ex.provisional_seconds, total))
    assert cc.n == 0, cc.names
    assert any(st == "busy" and text.startswith("provisional: 64 of 1024 draws") for st, text in states)
    for move, first_s, total in rows:  # the times, for the record (-s): this machine is shared
        print(f"{move}: provisional {first_s:.2f} s, full {total:.2f} s")
