"""Floquet monodromy against independent references: a finite-difference monodromy of the flow on a
non-stiff point, and an implicit (Radau) solve of the variational equation on a stiff point (both
stored: tests/helpers/oracles.py)."""

import numpy as np
import pytest
from helpers import oracles

import rsjax
from rsjax._floquet import floquet


def test_paper_point_against_finite_differences(oracle):
    p = rsjax.params()
    f = floquet(p)
    fd = np.asarray(oracle("floquet_fd_paper"))  # central differences of the DOP853 flow
    assert np.max(np.abs(f.monodromy - fd)) < 1e-6
    rho_fd = np.abs(np.linalg.eigvals(fd)).max()
    assert abs(f.spectral_radius - rho_fd) < 1e-6
    assert abs(f.spectral_radius - 0.95480) < 5e-6  # the independent stiff solver's value
    assert f.efold_time == pytest.approx(6.0 / np.log(1 / f.spectral_radius))


@pytest.mark.slow
def test_stiff_point_against_radau():
    p = rsjax.params(k_v=20.0, M=4.0, T=10.0)  # M T = 40, k_v = 20: stiff
    f = floquet(p)
    ref = oracles.radau_monodromy(p)
    rho_ref = np.abs(np.linalg.eigvals(ref)).max()
    assert abs(f.spectral_radius - rho_ref) < 1e-5, (f.spectral_radius, rho_ref)


def test_moderately_stiff_point_against_radau(oracle):
    p = rsjax.params(k_v=10.0, M=3.0, T=8.0)
    f = floquet(p)
    rho_ref = np.abs(np.linalg.eigvals(np.asarray(oracle("floquet_radau", 10.0, 3.0, 8.0)))).max()
    assert abs(f.spectral_radius - rho_ref) < 1e-5, (f.spectral_radius, rho_ref)


def test_vectorised_over_grid_matches_pointwise():
    ku = np.array([1.0, 3.0, 9.0])
    f = floquet(rsjax.params(k_u=ku[:, None], k_v=np.array([[2.0, 4.0]])))
    assert f.spectral_radius.shape == (3, 2)
    one = floquet(rsjax.params(k_u=9.0, k_v=2.0))
    assert f.spectral_radius[2, 0] == pytest.approx(float(one.spectral_radius), abs=1e-9)
    assert np.all(f.spectral_radius < 1)  # Theorem 1: locally exponentially stable


def test_bad_input():
    with pytest.raises(ValueError, match="k_v"):
        floquet(rsjax.params(k_v=-1.0))
    with pytest.raises(ValueError, match="steps"):
        floquet(rsjax.params(), steps=7)


def test_max_steps_below_the_first_doubling_is_refused_before_computing(monkeypatch):
    from rsjax import _floquet

    def never(*a, **k):
        raise AssertionError("computed before refusing")

    monkeypatch.setattr(_floquet, "_batched", never)
    with pytest.raises(ValueError, match=r"^max_steps: must be at least twice steps \(4096\).*got 16$"):
        floquet(rsjax.params(), max_steps=16)
    with pytest.raises(ValueError, match=r"^max_steps: .*\(64\).*got 32$"):
        floquet(rsjax.params(), steps=32, max_steps=32, strict=False)


def test_the_log_says_at_the_end_whether_every_rate_settled(caplog):
    with caplog.at_level("INFO", logger="rsjax"):
        floquet(rsjax.params(k_u=np.array([2.0, 3.0])))
    assert caplog.messages[-1].startswith("floquet: all 2 settled to rtol 1e-06, at most ")
    caplog.clear()
    with caplog.at_level("INFO", logger="rsjax"):
        f = floquet(rsjax.params(k_u=np.array([2.0, 3.0])), steps=16, max_steps=32, rtol=1e-12, strict=False)
    assert np.isnan(f.spectral_radius).all()
    assert caplog.messages[-1] == "floquet: 2 of 2 not settled within 32 steps per period (NaN)"
