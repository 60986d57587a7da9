"""Every figure rsjax draws: it renders, its axes are labelled (with units), and each --format
gives a non-empty file."""

from __future__ import annotations

import json

import matplotlib
import matplotlib.axes
import matplotlib.figure

matplotlib.use("Agg")
import jax  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import xarray as xr  # noqa: E402

import rsjax  # noqa: E402
from rsjax._sweep import GRID_KEYS  # noqa: E402


@pytest.fixture(autouse=True, scope="module")
def _float64():
    """The closed loop recomputed here with the pure-JAX regulator runs at the caller's
    precision: float64, as rsjax's own calls do."""
    with jax.enable_x64(True):
        yield


def _labelled(ax):
    assert ax.get_xlabel() and ax.get_ylabel(), (ax.get_xlabel(), ax.get_ylabel())
    assert "[" in ax.get_xlabel() and "[" in ax.get_ylabel(), (ax.get_xlabel(), ax.get_ylabel())


@pytest.fixture(scope="module")
def paper_solution():
    return rsjax.simulate(rsjax.PAPER_X0, tf=200.0)


@pytest.mark.parametrize("kind", ["state", "controls", "path", "norm"])
def test_solution_plots_by_default(paper_solution, kind):
    """No trajectory was kept (the default): plot() reruns the one it draws, with storing."""
    assert paper_solution.states is None
    ax = paper_solution.plot(kind).axes[0]  # a Figure, as every plot() returns
    _labelled(ax)
    assert ax.get_lines()
    if kind == "norm":
        assert ax.get_yscale() == "log"
        eps = [ln for ln in ax.get_lines() if ln.get_label().startswith("eps")]
        assert eps and np.allclose(eps[0].get_ydata(), 0.05)
    plt.close("all")


def test_default_plot_is_a_figure_of_state_norm_and_controls(paper_solution, tmp_path):
    fig = paper_solution.plot()
    assert isinstance(fig, matplotlib.figure.Figure) and len(fig.axes) == 3
    assert fig.axes[1].get_yscale() == "log"
    for ax in fig.axes:
        assert ax.get_ylabel() and "[" in ax.get_ylabel()
    assert "[" in fig.axes[-1].get_xlabel()
    fig.savefig(tmp_path / "f.pdf")
    assert (tmp_path / "f.pdf").stat().st_size > 1000
    plt.close(fig)


def test_any_trajectory_of_a_batch_is_rerun_as_it_ran():
    """with_trajectory reruns one trajectory with storing: the same step and parameter path, so
    the same bits as in the batch (storing changes no result)."""
    x0 = rsjax.sample_ics(20, 1.0, 0, "sphere")
    # the scalar parameter path (all equal) and the per-lane one (M varies)
    for p in (rsjax.params(), rsjax.params(M=np.linspace(1.0, 2.0, 20))):
        batch = rsjax.simulate(x0, p, tf=250.0)
        assert batch.converged.any()
        i = int(np.flatnonzero(batch.converged)[-1])  # one that enters the ball
        one = batch.with_trajectory(i, points=500)
        assert one.states is not None
        assert one.shape == () and one.states.shape[-1] == 5 and 400 <= one.states.shape[0] <= 502
        for k in ("hitting_time", "final_state", "period_norms", "effort", "entry_margin"):
            np.testing.assert_array_equal(getattr(one, k), getattr(batch, k)[i], err_msg=k)
    stored = rsjax.simulate(x0[:3], tf=100.0, options=rsjax.Options(store_every=10))
    assert stored.states is not None
    np.testing.assert_array_equal(stored.with_trajectory(2).states, stored.states[2])


def test_a_tol_run_says_how_to_plot():
    sol = rsjax.simulate(rsjax.PAPER_X0, tf=150.0, tol=0.05)
    with pytest.raises(ValueError, match="^store_every: a run with tol"):
        sol.plot()


def test_solution_plot_kind_is_checked(paper_solution):
    with pytest.raises(ValueError, match="^kind: "):
        paper_solution.plot("phase")


def test_floquet_settle_and_surface_plots(tmp_path):
    _labelled(rsjax.floquet(rsjax.params()).plot().axes[0])
    s = rsjax.settle(0.05, 0.3, count=16, tf=300.0, verify=False)
    ax = s.plot().axes[0]
    _labelled(ax)
    assert ax.get_yscale() == "log"
    _labelled(rsjax.settle_surface([0.05], [0.2, 0.3], count=8, tf=300.0).plot().axes[0])
    plt.close("all")


def _landscape(shape):
    """A landscape Dataset with the variables the figures read (values made up: this tests the
    drawing, the numbers are tested in test_sweep)."""
    axes = {
        k: np.linspace(1.0, 4.0, n) if n > 1 else np.array([rsjax.PAPER_VALUES[k]])
        for k, n in zip(GRID_KEYS, shape)
    }
    rng = np.random.default_rng(0)
    worst = 100 + 50 * rng.random(shape)
    worst.reshape(-1)[1] = np.inf  # one point where not every IC converged
    ds = xr.Dataset(
        {
            "hitting_time_max": (GRID_KEYS, worst),
            "peak_control_max": (GRID_KEYS, 2 + rng.random(shape)),
            "hitting_time_q90": (GRID_KEYS, worst * 0.8),
            "hitting_time_q90_low": (GRID_KEYS, worst * 0.7),
            "hitting_time_q90_high": (GRID_KEYS, worst * 0.9),
            "hitting_time_max_exceedance": (GRID_KEYS, np.full(shape, 0.05)),
        },
        coords=axes,
    )
    ds.attrs["config"] = json.dumps({"run": {"eps": 0.05, "tf": 600.0}})
    return ds.assign_coords(ic=np.arange(4))


@pytest.mark.parametrize("shape", [(5, 1, 1, 1), (4, 3, 1, 1), (3, 3, 2, 1), (3, 3, 2, 3)])
def test_landscapes_of_any_dimension_show_every_point(tmp_path, shape):
    ds = _landscape(shape)
    paths = rsjax.plot_landscape(ds, str(tmp_path), formats=("png", "svg"))
    n_varying = sum(n > 1 for n in shape)
    n_figures = 1 if n_varying == 1 else n_varying * (n_varying - 1) // 2
    assert len(paths) == 2 * n_figures
    for p in paths:
        assert (tmp_path / p.split("/")[-1]).stat().st_size > 1000


def test_landscape_format_is_checked(tmp_path):
    with pytest.raises(ValueError, match="^format: "):
        rsjax.plot_landscape(_landscape((3, 1, 1, 1)), str(tmp_path), formats=("jpeg",))


def test_tuning_path_plot():
    from rsjax._tune import Tuning

    hist = [
        dict(k_u=3.0 + i, k_v=4.0, M=1.5, T=6.0 - 0.1 * i, loss=1.0, metric=1.0, peak=2.0) for i in range(3)
    ]
    res = Tuning(
        metric="softmax_settling_surrogate",
        initial=hist[0],
        final=hist[-1],
        history=hist,
        final_step=2,
        worst_hitting_time_initial=140.0,
        worst_hitting_time_final=120.0,
        peak_control_initial=2.0,
        peak_control_final=2.0,
        held_out={},
        peak_control_bound=None,
        config={},
    )
    axes = res.plot().axes
    for ax in axes:
        _labelled(ax)
    plt.close("all")


def test_paper_figures_in_every_format(tmp_path):
    from rsjax.cli._paper import reproduce

    out = reproduce(str(tmp_path), tf=150.0, formats=("png", "pdf"))
    assert len(out["figures"]) == 8
    for p in out["figures"]:
        assert (tmp_path / p.split("/")[-1]).stat().st_size > 1000


def test_controls_panel_draws_what_the_closed_loop_applied():
    """Figure 2 (and Solution.plot's controls panel) read back against the regulator (16)-(17):
    before the hitting time the tracking law (13)-(14) at the stored state, from it on zero (the
    switch latches; the frozen state sits on |x^| = eps, where the law would switch back on)."""
    sol = rsjax.simulate(rsjax.PAPER_X0, tf=200.0, options=rsjax.Options(store_every=5))
    ax = sol.plot("controls").axes[0]
    assert sol.times is not None and sol.states is not None
    lines = {str(ln.get_label()).split()[0]: ln for ln in ax.get_lines() if str(ln.get_label())[:1] in "uv"}
    assert set(lines) == {"u", "v"}, [ln.get_label() for ln in ax.get_lines()]
    t = np.asarray(lines["u"].get_xdata())
    np.testing.assert_array_equal(t, sol.times)
    hit = float(sol.hitting_time)
    p = rsjax.params()
    want = []
    for ti, x in zip(sol.times, sol.states):
        if ti >= hit:
            want.append((0.0, 0.0))
            continue
        ref = rsjax.reference_values(rsjax.PAPER, ti, p.M, p.T)
        u, v = rsjax.regulator(rsjax.State(*x), ref, p.k_u, p.k_v, p.eps)
        want.append((float(u), float(v)))
    want = np.asarray(want)
    u_drawn, v_drawn = (np.asarray(lines[k].get_ydata(), dtype=float) for k in "uv")
    np.testing.assert_allclose(u_drawn, want[:, 0], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(v_drawn, want[:, 1], rtol=1e-12, atol=1e-12)
    after = t >= hit
    assert after.sum() > 100 and np.all(u_drawn[after] == 0)
    # the peaks drawn are the run's peaks (Solution.peak_u, peak_v), not a post-entry oscillation
    assert np.max(np.abs(v_drawn)) <= float(sol.peak_v) * (1 + 1e-9)
    assert np.max(np.abs(u_drawn)) <= float(sol.peak_u) * (1 + 1e-9)
    plt.close("all")


def test_a_quantile_bounded_only_below_is_not_drawn_as_a_plateau_to_tf():
    """The explorer's survival panel: a quantile whose upper confidence bound the sample cannot give
    (q0.99 of 256 draws) has its grey bar end at the estimate, and a dotted arrow says the rest;
    a bar drawn on to tf read as the survival curve levelling off at 0.01."""
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    from rsjax._plot._explore import _quantile_mark

    fig = Figure()
    ax = fig.subplots()
    ax.set_xlim(0.0, 600.0)
    open_top = _quantile_mark(ax, 0.99, {"value": 310.0, "ci_low": 280.0, "ci_high": None})
    bars = [a for a in open_top if isinstance(a, Line2D) and np.size(a.get_xdata()) == 2]
    assert len(bars) == 1 and np.max(bars[0].get_xdata()) == 310.0  # not on to 600 s
    assert any("no upper bound" in getattr(a, "get_text", lambda: "")() for a in open_top)
    # the arrow starts at the estimate and stays short (28 points), inside the panel
    (arrow,) = [a for a in open_top if getattr(a, "arrow_patch", None) is not None]
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    start = ax.transData.transform((310.0, 0.01))
    box = arrow.arrow_patch.get_window_extent(canvas.get_renderer())
    assert box.x0 >= start[0] - 2 and box.x1 <= start[0] + 28 * fig.dpi / 72 + 2
    closed = _quantile_mark(ax, 0.9, {"value": 250.0, "ci_low": 240.0, "ci_high": 262.0})
    bars = [a for a in closed if isinstance(a, Line2D) and np.size(a.get_xdata()) == 2]
    assert [np.asarray(b.get_xdata()).tolist() for b in bars] == [[240.0, 262.0]]
    assert not any("no upper bound" in getattr(a, "get_text", lambda: "")() for a in closed)
