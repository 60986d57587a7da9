"""Where some trajectories have not entered the eps-ball by tf, every report says T(eps, r) > tf
with their share, never a finite worst case: settle's summary, the CLI's text (it prints
summary()), Solution.summary, settle_surface, a landscape's summary, the explorer's numbers and
panels (whose slowest-trajectory panels then show a trajectory that did not converge, labelled
so). At (k_u, k_v) = (0.5, 10), tf = 600 s, a good share of the unit sphere does not converge."""

from __future__ import annotations

import re
from typing import Any

import matplotlib

matplotlib.use("Agg")
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

import rsjax  # noqa: E402

GAINS: dict[str, Any] = dict(k_u=0.5, k_v=10.0)
TF = 600.0
COUNT = 64  # the explorer's smallest count


@pytest.fixture(scope="module")
def slow_settle():
    return rsjax.settle(0.05, 1.0, count=COUNT, params=rsjax.params(**GAINS), tf=TF, verify=False)


def _no_finite_worst(text: str, res) -> None:
    """The text never offers the converged draws' maximum as T(eps, r) or as the worst case: it
    appears only as the slowest of those that converged, or as the exceedance bound's threshold."""
    t = f"{res.T_estimate:.4f}"
    for line in text.splitlines():
        if t in line:
            assert "the slowest that did" in line or "has a hitting time above" in line, line
    assert not re.search(r"T\(eps=[^)]*\) >= \d", text), text


def test_settle_says_beyond_tf_with_the_share(slow_settle):
    res = slow_settle
    assert 0 < res.not_converged_fraction < 1 and res.T_estimate is not None  # the case at hand
    assert res.beyond_tf == res.not_converged_fraction
    assert res.worst_text == "> 600 s"
    text = str(res.summary())
    head = text.splitlines()[0]
    assert head.startswith("T(eps=0.05, r=1) > 600 s: "), head
    assert f"{res.not_converged_fraction:.2%} of the {COUNT} draws" in head, head
    _no_finite_worst(text, res)
    d = res.to_dict()
    assert d["worst"] == "> 600 s" and d["beyond_tf"] == res.not_converged_fraction
    assert "not the worst case" in d["T_estimate_is"]
    _no_finite_worst(repr(res), res)
    # its survival figure marks tf, not the converged maximum, as where T lies beyond
    ax = res.plot().axes[0]
    labels = [ln.get_label() for ln in ax.get_lines()]
    assert any(lbl.startswith("T(eps, r) > tf = 600 s") for lbl in labels), labels
    assert not any(lbl.startswith("max found") for lbl in labels), labels


def test_the_batch_summary_says_beyond_tf(slow_settle):
    sol = slow_settle.solution
    s = sol.summary()
    n = s["not_converged"]
    assert n > 0
    (worst,) = [ln for ln in s.lines if ln.startswith("worst hitting time")]
    assert worst.startswith(f"worst hitting time: > 600 s ({n} of {COUNT}, {n / COUNT:.2%}, "), worst


def test_the_cli_prints_beyond_tf(capsys):
    from rsjax import cli

    code = cli.main(["settle", "--k-u", "0.5", "--k-v", "10", "--count", str(COUNT), "--tf", "600"])
    out = capsys.readouterr().out
    assert code in (0, None), out
    assert re.search(r"^T\(eps=0\.05, r=1\) > 600 s: \d+\.\d\d% of the 64 draws", out, re.M), out


def test_a_surface_point_beyond_tf_is_not_a_number():
    surf = rsjax.settle_surface([0.05], [1.0], count=COUNT, params=rsjax.params(**GAINS), tf=TF)
    assert surf.beyond_tf[0, 0] > 0
    (line,) = surf.summary().lines
    assert line.startswith(f"eps=0.05 r=1: T > 600 s ({surf.beyond_tf[0, 0]:.2%} not converged by tf)"), line
    ax = surf.plot().axes[0]
    (marks,) = [ln for ln in ax.get_lines() if "T > tf" in str(ln.get_label())]
    np.testing.assert_array_equal(marks.get_ydata(), [TF])
    sampled = [ln for ln in ax.get_lines() if str(ln.get_label()).endswith("sampled")][0]
    assert np.isnan(sampled.get_ydata()).all()  # no finite point drawn for it


def test_a_landscape_summary_names_the_points_beyond_tf():
    import json

    import xarray as xr

    keys = ("k_u", "k_v", "M", "T")
    worst = np.array([100.0, np.inf]).reshape(2, 1, 1, 1)
    ds = xr.Dataset(
        {
            "hitting_time_max": (keys, worst),
            "converged_fraction": (keys, np.array([1.0, 0.5]).reshape(2, 1, 1, 1)),
        },
        coords={"k_u": [3.0, 0.5], "k_v": [10.0], "M": [1.5], "T": [6.0]},
    )
    ds.attrs["config"] = json.dumps({"run": {"tf": TF}})
    from rsjax._summary import landscape_lines

    lines = landscape_lines(ds.assign_coords(ic=np.arange(4)), {"found": False})
    assert any(
        "1 of 2 grid points have a worst case > 600 s" in ln and "50.00% to 50.00%" in ln for ln in lines
    ), lines


def test_the_explorer_shows_a_trajectory_not_converged(slow_settle):
    from rsjax._explore import _page
    from rsjax._explore._answer import Computer
    from rsjax._explore._settings import Settings
    from rsjax._plot._explore import Panels

    s = Settings(**GAINS, count=COUNT, tf=TF).checked()
    comp = Computer(s)
    try:
        ans = comp(s)
    finally:
        comp.close()
    assert ans is not None  # nothing superseded the move
    assert ans.settle.not_converged_fraction == slow_settle.not_converged_fraction  # the same draws
    nums = ans.numbers()
    assert nums["worst"] == np.inf and nums["beyond_tf"] > 0
    html = _page.numbers(ans)
    assert f"&gt; 600 s ({nums['beyond_tf']:.2%} not converged by tf)" in html, html
    assert f"{ans.settle.T_estimate:.3f}" not in html
    # the slowest-trajectory panels: a trajectory that had not entered the ball by tf
    assert ans.slowest is not None and not ans.slowest_converged
    assert not bool(ans.slowest.converged) and not np.isfinite(float(ans.slowest.hitting_time))
    assert np.linalg.norm(np.asarray(ans.slowest.final_state)) > 0.05  # outside the ball at tf
    panels = Panels(Figure(figsize=(11, 7.5)))
    panels.update(ans)
    assert "NOT converged by tf = 600 s" in panels.norm.get_title(), panels.norm.get_title()
    assert "T(eps, r) > tf = 600 s" in panels.surv.get_title(), panels.surv.get_title()
    assert panels.s_max.get_xdata()[0] == TF
    assert panels.s_legend.get_texts()[1].get_text().startswith("tf: T(eps, r) exceeds it")


def test_a_tuning_verdict_beyond_tf_is_not_inf():
    from rsjax._summary import tuning_lines

    d = dict(
        initial={"k_u": 0.5},
        final={"k_u": 3.0},
        config={"count": 4, "verify_tf": TF},
        worst_hitting_time_initial=None,  # some training IC had not converged by the verdict's tf
        worst_hitting_time_final=62.5,
        peak_control_initial=3.0,
        peak_control_final=2.0,
        peak_control_bound=None,
        held_out={},
    )
    (verdict,) = [ln for ln in tuning_lines(d) if ln.startswith("worst hitting time")]
    assert "): > 600 s -> 62.50 s;" in verdict, verdict
