"""The interactive explorer (rsjax.explore), driven from Python as a user's clicks would drive it:
slider values set, the heatmap clicked through its handler. Every answer is checked against the
public API for the same settings (rsjax.settle, rsjax.simulate, rsjax.floquet), and no move may
compile anything. The real-browser test is tests/explore/test_explore_browser.py."""

from __future__ import annotations

import html
import json
import re
from typing import Any

import numpy as np
import pytest
from helpers import CompileCounter

import rsjax
from rsjax import _engine
from rsjax._explore._tour import COUNT_MOVES, TOUR

pytest.importorskip("ipywidgets")

SMALL: dict[str, Any] = dict(count=64, landscape=None, background=False)


def settle_for(s) -> rsjax.Settle:
    """What the explorer claims each answer is."""
    return rsjax.settle(
        s.eps,
        s.radius,
        count=s.count,
        seed=s.seed,
        measure=s.measure,
        params=rsjax.params(k_u=s.k_u, k_v=s.k_v, M=s.M, T=s.T),
        tf=s.tf,
        dt=s.dt,
        verify=False,
    )


def shown(ex) -> dict:
    """The numbers as the page shows them (the data attributes a browser reads)."""
    page = ex.numbers.value
    vals = {m[0]: float(m[1]) for m in re.findall(r'data-name="(\w+)" data-value="([^"]+)"', page)}
    found = re.search(r"data-json='([^']+)'", page)
    assert found is not None, page
    settings = json.loads(html.unescape(found[1]))
    return vals | {"settings": settings}


def assert_matches_api(ex):
    s = ex.settings
    ref = settle_for(s)
    ans = ex.answer
    assert ans.settings == s
    np.testing.assert_array_equal(ans.settle.hitting_times, ref.hitting_times)
    page = shown(ex)
    assert page["settings"] == s.to_dict()
    assert page["median"] == ref.quantiles["0.5"]["value"]
    assert page["q90"] == ref.quantiles["0.9"]["value"]
    assert page["worst"] == ref.T_estimate
    assert page["not_converged"] == ref.not_converged_fraction + ref.failed_fraction
    f = rsjax.floquet(rsjax.params(k_u=s.k_u, k_v=s.k_v, M=s.M, T=s.T))
    assert page["rho"] == float(f.spectral_radius)
    assert page["efold"] == float(f.efold_time)
    # the slowest trajectory drawn is the batch's: same start, same hitting time to the bit
    assert ans.slowest.initial_state.tolist() == ref.worst_x0
    assert float(ans.slowest.hitting_time) == ref.T_estimate
    return ref


@pytest.fixture(scope="module")
def ex():
    e = rsjax.explore(**SMALL)
    yield e
    e.close()


def test_first_answer_is_the_apis(ex):
    assert ex.generation == 1 and ex.error is None
    assert 'data-state="ready"' in ex.status.value
    ref = assert_matches_api(ex)
    assert ex.settings.to_dict() == dict(
        k_u=3.0,
        k_v=4.0,
        M=1.5,
        T=6.0,
        eps=0.05,
        radius=1.0,
        count=64,
        seed=0,
        measure="sphere",
        tf=600.0,
        dt=0.01,
    )
    assert ref.T_estimate is not None
    assert ex.panels.value[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_tour_compiles_nothing_after_the_first_answer(ex):
    """Every move of the fixed tour (the slider ranges' ends and corners, rsjax._explore._tour) and
    the count slider end to end, counted from the first answer on: the explorer built every kernel
    its ranges can need meanwhile."""
    assert ex.kernels >= 8  # fast, careful, stiff and both locates of each of its two configurations
    before = _engine.compiles()
    with CompileCounter() as cc:
        for move in TOUR + COUNT_MOVES:
            g = ex.generation
            ex.set(**move)
            assert ex.generation == g + 1 and ex.error is None, (move, ex.error)
            assert all(getattr(ex.settings, k) == v for k, v in move.items())
    assert len(TOUR) >= 20
    assert cc.n == 0 and _engine.compiles() == before, f"compiled: {cc.names}"
    ex.set(k_u=2.3, k_v=3.1, M=1.7, T=6.5, eps=0.06, radius=0.9, count=64)
    assert_matches_api(ex)


def test_one_stored_state_count_for_every_T_of_the_slider():
    """The states kept are static in the engine: one stride keeps the same number of them at every
    T the slider offers (their batches have 60000 or 60001 steps at the default tf and dt)."""
    from rsjax._explore._answer import POINTS, Storing, _steps
    from rsjax._explore._settings import SLIDERS, Settings
    from rsjax._params import steps_per_period

    st = Storing.for_range(600.0, 0.01, (6.0,))
    steps = {T: _steps(600.0, 0.01, T) for T in SLIDERS["T"].values()}
    assert {60000, 60001} <= set(steps.values())
    assert {-(-n // st.every) for n in steps.values()} == {st.n_store}
    assert 0.9 * POINTS < st.n_store <= 1.1 * POINTS
    # Solution.with_trajectory strides by ceil(steps / points): the points asked give this stride
    for T in (2.0, 2.3, 6.0, 12.0):
        s = Settings(T=T)
        n = 600.0 * steps_per_period(T, 0.01) / T
        assert -(-n // st.points(s)) == st.every


def test_status_line_gives_each_stage_as_measured(ex):
    ex.set(k_u=2.0)  # new gains: their Floquet rate is computed
    sec = ex.seconds
    assert sec["settle"] > 0 and sec["floquet"] > 0 and sec["drawing"] > 0
    assert f"settle {sec['settle']:.2f}" in ex.status.value
    assert f"Floquet {sec['floquet']:.2f} on its own thread" in ex.status.value
    ex.set(eps=0.07)  # the same gains: the rate is reused, and the line says so
    assert ex.seconds["floquet"] == 0.0 and "Floquet rate reused" in ex.status.value
    ex.set(count=512)  # in slices: a provisional answer from the first, then the full one
    assert f"provisional answer after {ex.seconds['provisional']:.2f}" in ex.status.value
    assert f"slowest trajectory {ex.seconds['slowest']:.2f}" in ex.status.value
    ex.set(count=64, k_u=3.0, eps=0.05)


def test_controls_of_the_slowest_are_zero_from_its_hitting_time(ex):
    sol = ex.answer.slowest
    u, v = sol.controls()
    after = sol.times >= sol.hitting_time
    assert after.any() and (~after).any()
    assert np.all(u[after] == 0) and np.all(v[after] == 0)
    assert np.any(u[~after] != 0)


def test_slider_values_outside_range_or_unknown_are_refused(ex):
    with pytest.raises(ValueError, match="^k_u: must be a number in"):
        ex.set(k_u=100.0)
    with pytest.raises(ValueError, match="^count: must be one of"):
        ex.set(count=100)
    with pytest.raises(ValueError, match="^kv: not a slider"):
        ex.set(kv=1.0)
    with pytest.raises(ValueError, match="^k_u: must be in the slider's range"):
        rsjax.explore(k_u=-1.0, **SMALL)
    with pytest.raises(ValueError, match="^measure: must be one of"):
        rsjax.explore(measure="mixed", **SMALL)
    with pytest.raises(ValueError, match="^dt:"):
        rsjax.explore(dt=1.0, **SMALL)
    with pytest.raises(ValueError, match="^heatmap_num: must be an integer >= 2"):
        rsjax.explore(heatmap_num=1, **SMALL)
    with pytest.raises(ValueError, match="^landscape: must be a .nc or .zarr"):
        rsjax.explore(count=64, landscape="out.csv", background=False)


def test_copied_python_call_reproduces_the_numbers(ex):
    scope: dict = {}
    code = ex.python_call().replace("print(s.summary(), f, sep='\\n')\n", "")
    exec(code, scope)
    page = shown(ex)
    assert scope["s"].quantiles["0.5"]["value"] == page["median"]
    assert scope["s"].T_estimate == page["worst"]
    assert float(scope["f"].spectral_radius) == page["rho"]
    # the copy buttons carry the same text
    assert html.escape(ex.python_call(), quote=True) in ex.copy.value
    assert html.escape(ex.toml(), quote=True) in ex.copy.value


def test_copied_toml_is_a_sweep_of_the_same_point(ex, tmp_path):
    path = tmp_path / "explore.toml"
    path.write_text(ex.toml().replace("out/sweeps/explore.nc", str(tmp_path / "explore.nc")))
    cfg = rsjax.load_config(str(path))
    assert cfg["initial_conditions"]["count"] == ex.settings.count
    ds = rsjax.run_sweep(cfg)
    # the sweep passes its parameters per lane (Options.share_params=False), the explorer as
    # scalars: the same trajectories up to rounding
    assert float(ds["hitting_time_max"].squeeze()) == pytest.approx(shown(ex)["worst"], rel=1e-9)


def test_a_heatmap_click_moves_the_gains_there():
    land = rsjax.landscape(k_u=[1.5, 3.0], k_v=[2.0, 4.0], count=8, floquet=False)
    ex = rsjax.explore(count=64, landscape=land, background=False)  # pyright: ignore[reportArgumentType]  (explore's landscape is unannotated: a Landscape, a Dataset, a path, "compute" or None)
    try:
        assert ex.heatmap is not None and ex.heatmap.best is not None
        assert ex.heat_image.value[:4] == b"\x89PNG"
        target = (2.2, 2.8)
        x, y = ex._heat_view.ax.transData.transform(target)  # display pixels, origin at the bottom
        height = ex._heat_view.fig.get_size_inches()[1] * ex._heat_view.fig.dpi
        g = ex.generation
        ex.click_heatmap({"type": "click", "dataX": x, "dataY": height - y})
        assert ex.generation == g + 1
        # to the slider's grid value nearest the point clicked (its values are 5% apart)
        from rsjax._explore._settings import SLIDERS

        assert ex.settings.k_u == SLIDERS["k_u"].nearest(target[0]) == pytest.approx(target[0], rel=0.03)
        assert ex.settings.k_v == SLIDERS["k_v"].nearest(target[1]) == pytest.approx(target[1], rel=0.03)
        assert_matches_api(ex)
        # a click on the colour bar or the margins moves nothing
        ex.click_heatmap({"type": "click", "dataX": 1.0, "dataY": 1.0})
        assert ex.generation == g + 1
    finally:
        ex.close()


def test_a_newer_move_supersedes_a_running_one():
    ex = rsjax.explore(count=64, landscape=None, background=True).wait()  # pyright: ignore[reportArgumentType]  (as above)
    try:
        g = ex.generation
        values = [1.1, 1.3, 1.6, 2.0, 2.6]
        for k in values:  # faster than answers come: each returns at once
            ex.set(k_u=k)
        ex.wait()
        # the first move may finish, every later one but the last is dropped unanswered
        assert 1 <= ex.generation - g <= 2
        assert ex.answer is not None and ex.answer.settings.k_u == values[-1] == ex.settings.k_u
        assert 'data-state="ready"' in ex.status.value
        assert_matches_api(ex)
    finally:
        ex.close()


def test_worker_serves_the_newest_move_and_drops_the_superseded():
    """rsjax._explore._worker alone: moves that come in while one is served supersede it; the one
    being served sees superseded() turn true, and the once-tasks run when no move waits."""
    import threading

    from rsjax._explore._worker import Worker

    served, dropped, idle = [], [], []
    started, gate = threading.Event(), threading.Event()

    def serve(n, payload, superseded):
        if n == 1:
            started.set()
            gate.wait(10)  # the first move is slow: the next ones come in meanwhile
        (dropped if superseded() else served).append(payload)

    w = Worker(serve, lambda: idle.append(len(served)), background=True)
    try:
        w.request("a")
        assert started.wait(10)
        for p in ("b", "c", "d"):
            w.request(p)
        gate.set()
        assert w.wait(10)
        assert dropped == ["a"] and served == ["d"] and idle[-1] == 1
    finally:
        w.close()
