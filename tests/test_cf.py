"""rsjax._cf and the datasets built with it: CF units, long names, flags, named product dims."""

from __future__ import annotations

import warnings

import cf_xarray  # noqa: F401  (registers the .cf accessor)
import numpy as np
import pytest
import xarray as xr

import rsjax
from rsjax._cf import VOCABULARY


def _assert_cf(ds):
    """Every variable and coordinate has a long_name, and units unless it is a flag or a label;
    the status carries CF flags matching rsjax.Status; the global attributes are there."""
    for name in ds.variables:
        v = ds[name]
        if name in VOCABULARY:
            assert "long_name" in v.attrs, name
            if name != "status" and v.dtype != bool and v.dtype.kind not in "US":
                assert v.attrs["units"] == VOCABULARY[name][0], name
    for attr in ("Conventions", "title", "history", "source"):
        assert attr in ds.attrs, attr
    assert ds.attrs["Conventions"].startswith("CF-")
    assert ds.attrs["source"] == f"rsjax {rsjax.__version__}"
    if "status" in ds:
        meanings = ds["status"].attrs["flag_meanings"].split()
        for value, meaning in zip(ds["status"].attrs["flag_values"], meanings):
            assert (meaning == "not_computed" and value == rsjax.Status.RUNNING) or rsjax.Status(
                int(value)
            ).label == meaning


def test_status_enum_messages_and_solution_summary():
    assert [int(s) for s in rsjax.Status] == [0, 1, 2, 3]
    assert rsjax.Status.CONVERGED.label == "converged" and rsjax.Status.FAILED.message
    sol = rsjax.simulate(rsjax.PAPER_X0, tf=200.0)
    assert sol.status == rsjax.Status.CONVERGED and sol.success
    assert sol.message.startswith("1 trajectories: 1 converged")
    short = rsjax.simulate(rsjax.PAPER_X0, tf=50.0)
    assert not short.success and "not_converged" in short.message
    assert short.status_names[()] == rsjax.Status.NOT_CONVERGED.label


def test_product_batch_has_named_dims_and_parameters_as_coordinates(tmp_path):
    x0 = rsjax.sample_ics(3, 1.0, 0, "sphere")
    p = rsjax.params(k_u=np.array([2.0, 3.0]), k_v=np.array([1.0, 4.0, 5.0])[:, None])
    sol = rsjax.simulate(x0, p, tf=60.0, product=True)
    ds = sol.to_xarray()
    assert ds["hitting_time"].dims == ("ic", "k_v", "k_u")
    np.testing.assert_array_equal(ds["k_u"].values, [2.0, 3.0])
    np.testing.assert_array_equal(ds["k_v"].values, [1.0, 4.0, 5.0])
    assert float(ds["M"]) == 1.5 and "M" in ds.coords
    np.testing.assert_array_equal(ds["hitting_time"].values, sol.hitting_time)
    _assert_cf(ds)
    assert ((ds["status"].cf == "not_converged").values == (sol.status == rsjax.Status.NOT_CONVERGED)).all()
    path = tmp_path / "s.nc"
    ds.to_netcdf(path)
    back = xr.open_dataset(path)
    assert back["hitting_time"].attrs["units"] == "s" and back["k_u"].attrs["units"] == "s-1"


def test_broadcast_batch_keeps_per_trajectory_parameters_as_coordinates():
    x0 = rsjax.sample_ics(4, 1.0, 0, "sphere")
    sol = rsjax.simulate(x0, rsjax.params(M=np.linspace(1.0, 2.0, 4)), tf=30.0)
    ds = sol.to_xarray()
    assert ds["hitting_time"].dims == ("batch_0",)
    assert ds["M"].dims == ("batch_0",) and "M" in ds.coords
    assert sol.to_xarray(dims=("ic",))["hitting_time"].dims == ("ic",)


def test_floquet_settle_and_surface_datasets():
    f = rsjax.floquet(rsjax.params(k_u=np.array([2.0, 3.0])))
    ds = f.to_xarray()
    assert ds["spectral_radius"].dims == ("k_u",)
    np.testing.assert_array_equal(ds["spectral_radius"].values, f.spectral_radius)
    _assert_cf(ds)
    s = rsjax.settle(0.05, 0.3, count=16, tf=300.0, verify=False)
    ds = s.to_xarray()
    _assert_cf(ds)
    assert ds.cf.axes["T"] == ["time"]
    np.testing.assert_array_equal(ds["hitting_time"].values, s.hitting_times)
    surf = rsjax.settle_surface([0.05, 0.1], [0.3], count=8, tf=300.0)
    ds = surf.to_xarray()
    _assert_cf(ds)
    assert ds["T_estimate"].dims == ("eps", "r")


@pytest.mark.parametrize("rho, expected", [(1.0, np.inf), (1.2, np.inf), (np.nan, np.nan)])
def test_efold_time_metric_follows_floquet_where_rho_is_not_below_1(monkeypatch, rho, expected):
    """One convention: +inf where rho >= 1 (no local decay, as rsjax.floquet), NaN where rho is
    unknown; and rsjax.gradient gives neither a gradient."""
    import jax.numpy as jnp

    from rsjax import _metrics

    monkeypatch.setattr(_metrics, "spectral_radius", lambda params, **kw: jnp.asarray(rho) + 0.0 * params.T)
    out = float(_metrics.efold_time(rsjax.params(), steps=64))
    assert (np.isinf(out) and out > 0) if np.isinf(expected) else np.isnan(out)


# a settle export writes to Zarr and netCDF without a warning (its state coordinate is of
# variable-length strings: a fixed-width unicode dtype has no Zarr V3 specification)
def test_a_settle_export_warns_of_nothing(tmp_path):
    s = rsjax.settle(0.05, 0.3, count=4, tf=50.0, verify=False)
    ds = s.to_xarray()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ds.to_zarr(tmp_path / "s.zarr", mode="w", consolidated=False)
        ds.to_netcdf(tmp_path / "s.nc")
    assert list(ds["state"].values) == ["x", "y", "z1", "z2", "z3"]
