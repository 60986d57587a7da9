# pyright: basic
"""rsjax._landscape: one name per concept across the API: the initial conditions' distribution is
``measure`` in settle, settle_surface, explore and landscape (landscape's former ``kind=`` still
works, with a DeprecationWarning)."""

import warnings
from typing import Any

import numpy as np
import pytest

import rsjax


def test_landscape_takes_measure_and_kind_with_a_deprecation_warning():
    kw: dict[str, Any] = dict(k_u=3.0, count=2, radius=0.3, tf=50.0, floquet=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        land = rsjax.landscape(measure="ball", **kw)
    assert land.dataset.attrs["measure"] == "uniform in the ball of radius 0.3"
    with pytest.warns(DeprecationWarning, match="measure="):
        old = rsjax.landscape(kind="ball", **kw)
    assert old.dataset.attrs["measure"] == land.dataset.attrs["measure"]
    np.testing.assert_array_equal(old["hitting_time"].values, land["hitting_time"].values)
    with pytest.raises(TypeError, match="'knd'"):
        rsjax.landscape(knd="ball", **kw)
