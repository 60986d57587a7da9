"""Grid figures draw each cell centred on its grid value in the axis's own scale: the edges are
read back from the drawn matplotlib artists (QuadMesh coordinates), for the landscape's heatmap
(one figure and facets), Landscape.plot, the tuning path's landscape and the explorer's heatmap."""

from __future__ import annotations

import json
import types
import warnings

import matplotlib

matplotlib.use("Agg")
import matplotlib.figure  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import xarray as xr  # noqa: E402
from matplotlib.collections import QuadMesh  # noqa: E402

import rsjax  # noqa: E402
from rsjax._plot._grid import cell_edges  # noqa: E402

KEYS = ("k_u", "k_v", "M", "T")
ISSUE_GRID = np.geomspace(0.5, 12, 4)  # what `--set grid.k_u.num=4` makes of the shipped plane


def _dataset(**axes):
    """A landscape Dataset whose worst case is a known function of the gains (the drawing is
    tested here, the numbers in the sweep's tests): 100 k_u + k_v, inf at one point."""
    coords = {k: np.atleast_1d(np.asarray(axes.get(k, rsjax.PAPER_VALUES[k]), float)) for k in KEYS}
    shape = tuple(len(coords[k]) for k in KEYS)
    ku, kv = np.meshgrid(coords["k_u"], coords["k_v"], indexing="ij")
    worst = np.broadcast_to((100 * ku + kv)[:, :, None, None], shape).copy()
    worst[0, -1] = np.inf  # not every IC converged there
    ds = xr.Dataset(
        {
            "hitting_time_max": (KEYS, worst),
            "peak_control_max": (KEYS, np.full(shape, 2.0)),
            "hitting_time_q90": (KEYS, worst * 0.8),
            "hitting_time_q90_low": (KEYS, worst * 0.7),
            "hitting_time_q90_high": (KEYS, worst * 0.9),
            "hitting_time_max_exceedance": (KEYS, np.full(shape, 0.05)),
        },
        coords=coords,
    )
    ds.attrs["config"] = json.dumps({"run": {"eps": 0.05, "tf": 600.0, "dt": 0.01}})
    ds.attrs["measure"] = "sphere"
    return ds.assign_coords(ic=np.arange(4))


def _meshes(fig):
    """(axes, x edges, y edges, values) of every heatmap drawn on ``fig`` (colour bars left out)."""
    out = []
    for ax in fig.axes:
        if ax.get_label() == "<colorbar>":
            continue
        for c in ax.collections:
            if isinstance(c, QuadMesh):
                xy = np.asarray(c.get_coordinates())
                values = c.get_array()
                assert values is not None  # a heatmap's mesh holds its values
                z = np.ma.getdata(values).reshape(xy.shape[0] - 1, -1)
                out.append((ax, xy[0, :, 0], xy[:, 0, 1], z))
    return out


def _log_centres(edges):
    return np.sqrt(edges[1:] * edges[:-1])


def test_cell_edges_in_each_scale():
    np.testing.assert_allclose(cell_edges([1.0, 4.0, 16.0]), [0.5, 2.0, 8.0, 32.0])  # log: x4 apart
    np.testing.assert_allclose(cell_edges([1.0, 2.0, 3.0]), [0.5, 1.5, 2.5, 3.5])  # linear
    np.testing.assert_allclose(cell_edges([1.0, 100.0], log=False), [-48.5, 50.5, 149.5])
    with pytest.raises(ValueError, match="positive"):
        cell_edges([-1.0, 1.0], log=True)


def test_the_issue_grid_is_drawn_on_geometric_midpoints():
    """np.geomspace(0.5, 12, 4) on log axes: every cell is centred on its gain in log space (the
    arithmetic midpoints 0.97, 2.8, 8.08 would make the 0.5 column fill half the plot)."""
    land = rsjax.Landscape.from_dataset(_dataset(k_u=ISSUE_GRID, k_v=ISSUE_GRID))
    fig = land.plot()
    assert isinstance(fig, matplotlib.figure.Figure)
    ((ax, xe, ye, z),) = _meshes(fig)
    assert ax.get_xscale() == ax.get_yscale() == "log"
    for edges in (xe, ye):
        np.testing.assert_allclose(_log_centres(edges), ISSUE_GRID, rtol=1e-12)
        widths = np.diff(np.log(edges))
        np.testing.assert_allclose(widths, widths[0], rtol=1e-12)  # equal cells on the log axis
        assert not np.allclose(edges[1:-1], (ISSUE_GRID[1:] + ISSUE_GRID[:-1]) / 2)
    # the colour of each cell is the worst case at its own gains
    ku, kv = np.meshgrid(ISSUE_GRID, ISSUE_GRID, indexing="xy")
    want = 100 * ku + kv
    want[-1, 0] = np.nan  # the point where not every IC converged is blank
    np.testing.assert_allclose(np.where(np.ma.getmaskarray(z) | ~np.isfinite(z), np.nan, z), want)
    # the paper's star at k_u = 3 is not a grid value: it lies in the cell of the gain nearest it
    # on the log axis (4.16, not 1.44)
    i = np.searchsorted(xe, 3.0) - 1
    nearest = ISSUE_GRID[np.argmin(np.abs(np.log(ISSUE_GRID) - np.log(3.0)))]
    assert ISSUE_GRID[i] == nearest
    plt.close("all")


def test_the_paper_star_lands_in_its_own_cell():
    """A log grid that holds the paper's gains (k_u = 3, k_v = 4): the star is drawn at the centre
    (in log space) of the cell whose colour is the worst case at (3, 4)."""
    ku, kv = np.array([1.0, 3.0, 9.0]), np.array([1.0, 4.0, 16.0])
    fig = rsjax.Landscape.from_dataset(_dataset(k_u=ku, k_v=kv)).plot(("k_v", "k_u"))
    ((ax, xe, ye, z),) = _meshes(fig)
    (star,) = [ln for ln in ax.get_lines() if ln.get_label() == "paper"]
    sx, sy = float(star.get_xdata()[0]), float(star.get_ydata()[0])
    assert (sx, sy) == (3.0, 4.0)
    i, j = np.searchsorted(xe, sx) - 1, np.searchsorted(ye, sy) - 1
    np.testing.assert_allclose((_log_centres(xe)[i], _log_centres(ye)[j]), (sx, sy), rtol=1e-12)
    assert z[j, i] == 100 * 3.0 + 4.0
    plt.close("all")


def test_facets_and_a_linear_axis_keep_their_own_scale(tmp_path):
    """Four varying axes: every facet of every figure has log cells on the log-spaced gains and
    arithmetic ones on a linear M; the figures are written only where out_dir is given."""
    ds = _dataset(k_u=ISSUE_GRID, k_v=ISSUE_GRID[:3], M=[1.0, 1.5, 2.0], T=[5.0, 6.0])
    land = rsjax.Landscape.from_dataset(ds)
    fig = land.plot(("k_u", "M"), out_dir=str(tmp_path / "figs"))
    written = sorted(p.name for p in (tmp_path / "figs").iterdir())
    assert written == sorted(f"landscape_{a}_{b}.png" for i, a in enumerate(KEYS) for b in KEYS[i + 1 :])
    meshes = _meshes(fig)
    assert len(meshes) == 3 * 2  # facets over k_v (col) and T (row)
    for ax, xe, ye, _ in meshes:
        assert ax.get_xscale() == "log" and ax.get_yscale() == "linear"
        np.testing.assert_allclose(_log_centres(xe), ISSUE_GRID, rtol=1e-12)
        np.testing.assert_allclose((ye[1:] + ye[:-1]) / 2, [1.0, 1.5, 2.0], rtol=1e-12)
    plt.close("all")


def test_landscape_plot_writes_nothing_without_a_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    land = rsjax.Landscape.from_dataset(_dataset(k_u=ISSUE_GRID, k_v=ISSUE_GRID))
    assert isinstance(land.plot("k_u"), matplotlib.figure.Figure)
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(ValueError, match="^axes: "):
        land.plot(("M", "T"))
    with pytest.warns(DeprecationWarning, match="plot_landscape"):
        paths = land.plot(str(tmp_path / "old"))  # the former plot(out_dir): the paths, deprecated
    assert isinstance(paths, list)
    assert [p.rsplit("/", 1)[-1] for p in paths] == ["landscape_k_u_k_v.png"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        land.plot(out_dir=str(tmp_path / "new"))
    assert (tmp_path / "new" / "landscape_k_u_k_v.png").stat().st_size > 1000
    plt.close("all")


def test_a_landscape_repr_names_its_step():
    ds = _dataset(k_u=ISSUE_GRID, k_v=ISSUE_GRID)
    assert "dt 0.01 s" in repr(rsjax.Landscape.from_dataset(ds)).splitlines()[0]
    ds.attrs["config"] = json.dumps({"run": {"eps": 0.05, "tf": 600.0, "tol": 0.001}})
    assert "tol 0.001 s" in repr(rsjax.Landscape.from_dataset(ds)).splitlines()[0]


def test_the_tuning_path_and_the_explorer_heatmap_use_the_same_edges():
    from rsjax._explore._heatmap import Heatmap
    from rsjax._plot._explore import HeatmapView
    from rsjax._plot._tune import plot_tuning_path

    # what the drawing reads of a Tuning (Tuning.plot calls it so)
    res = types.SimpleNamespace(history=[dict(k_u=3.0, k_v=4.0, M=1.5, T=6.0)] * 2, final_step=1)
    ds = _dataset(k_u=ISSUE_GRID, k_v=ISSUE_GRID)
    fig = plot_tuning_path(res, ds)
    assert isinstance(fig, matplotlib.figure.Figure)
    heat = Heatmap(ISSUE_GRID, ISSUE_GRID, np.ones((4, 4)), None, (1.5, 6.0, 0.05, 1.0), "t")
    view = HeatmapView(matplotlib.figure.Figure(), heat)
    for f in (fig, view.fig):
        ((ax, xe, ye, _),) = _meshes(f)
        assert ax.get_xscale() == "log"
        for edges in (xe, ye):
            np.testing.assert_allclose(_log_centres(edges), ISSUE_GRID, rtol=1e-12)
    plt.close("all")
