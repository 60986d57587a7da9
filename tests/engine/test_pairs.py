"""The embedded pairs are data (rsjax._engine._pairs): each is checked here against what its
tableau claims, independently of the engine. One step of the tracking closed loop (1) + (13)-(14)
(rsjax._oracles.paper_rhs, numpy) against SciPy's DOP853 at rtol 1e-13 has a local error of order
h^(order + 1) for the propagated solution and h^(e_order + 1) for the embedded one; the slope of
log error against log h shows both. The consistency conditions (rows of a sum to c, the weights
to 1) are exact."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from rsjax._engine._pairs import PAIRS
from rsjax._oracles import paper_rhs

T0 = 0.4
Y0 = np.array([0.3, -0.2, 0.1, -1.0, 1.0])


def _f(t, y):
    return paper_rhs(t, y, 3.0, 4.0, 1.5, 6.0, True)  # the paper's point, first half period


def _step(pair, h, weights):
    ks = []
    for q in range(len(pair.c)):
        y = Y0 + h * sum(a * k for a, k in zip(pair.a[q], ks))
        ks.append(_f(T0 + pair.c[q] * h, y))
    return Y0 + h * sum(w * k for w, k in zip(weights, ks))


def _exact(h):
    sol = solve_ivp(_f, (T0, T0 + h), Y0, method="DOP853", rtol=1e-13, atol=1e-15)
    return sol.y[:, -1]


def _slope(pair, weights):
    # steps where the higher order's error stays well above rounding (1e-13 and up)
    hs = (0.2 if pair.order > 5 else 0.1) / np.array([1.0, 2.0, 4.0])
    err = np.array([np.abs(_step(pair, h, weights) - _exact(h)).max() for h in hs])
    return np.polyfit(np.log(hs), np.log(err), 1)[0]


@pytest.mark.parametrize("name", sorted(PAIRS))
def test_pair_is_consistent(name):
    pair = PAIRS[name]
    assert len(pair.a) == len(pair.c) == len(pair.b) == len(pair.e)
    for q, row in enumerate(pair.a):
        assert len(row) == q
        assert sum(row) == pytest.approx(pair.c[q], abs=1e-14)
    assert sum(pair.b) == pytest.approx(1.0, abs=1e-14)
    assert sum(pair.e) == pytest.approx(0.0, abs=1e-14)  # the embedded weights sum to 1 too
    if pair.fsal:  # the last stage is the new state
        assert pair.a[-1] == pytest.approx(pair.b[:-1], abs=1e-15) and pair.b[-1] == 0.0
        assert pair.c[-1] == 1.0


@pytest.mark.parametrize("name", sorted(PAIRS))
def test_pair_orders_from_the_local_error(name):
    pair = PAIRS[name]
    embedded = tuple(b - e for b, e in zip(pair.b, pair.e))
    # at least the claimed orders (Dormand and Prince made the fifth order's h^6 term small, so at
    # these steps h^7 still shows); the estimate is of the lower order, a full order below
    high, low = _slope(pair, pair.b), _slope(pair, embedded)
    assert high >= pair.order + 1 - 0.3
    assert low == pytest.approx(pair.e_order + 1, abs=0.3)
    assert high - low >= 0.9
