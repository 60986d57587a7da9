"""rsjax._stats: the intervals and bounds settle and sweeps report do what they say, checked on a
distribution with known quantiles (the unit exponential, F(t) = 1 - exp(-t)) by repetition.
Vectorised over the repetitions: no JAX, well under a few seconds."""

import numpy as np
import pytest
from scipy.stats import binom, binomtest

import rsjax
from rsjax._stats import (
    exceedance_bound,
    kaplan_meier,
    order_statistic_ranks,
    quantile_interval,
    survival_at,
)

REPS, N = 2000, 400


@pytest.mark.parametrize("q", [0.5, 0.9])
def test_order_statistic_intervals_cover_the_true_quantile(q):
    lo, hi = order_statistic_ranks(N, q, 0.95)
    x = np.sort(np.random.default_rng(13).exponential(size=(REPS, N)), axis=1)
    truth = -np.log1p(-q)
    cover = np.mean((x[:, lo] <= truth) & (truth <= x[:, hi]))
    assert 0.93 <= cover <= 0.97, cover
    # the exact coverage of these ranks (the count below the quantile is binomial) agrees
    exact = binom.cdf(hi, N, q) - binom.cdf(lo, N, q)
    assert exact >= 0.95 and abs(cover - exact) < 0.015
    # and quantile_interval picks those order statistics from one sample
    d = quantile_interval(x[0], q)
    assert (d["ci_low"], d["ci_high"]) == (x[0, lo], x[0, hi])
    assert d["value"] == np.quantile(x[0], q, method="inverted_cdf")


def test_censored_draws_give_no_number_beyond_tf():
    tau = np.r_[np.arange(1.0, 91.0), np.full(10, np.inf)]  # 10 of 100 censored at tf
    d = quantile_interval(tau, 0.9)
    assert d["value"] == 90.0 and d["ci_high"] is None and d["ci_low"] is not None
    assert quantile_interval(tau, 0.99)["value"] is None
    assert order_statistic_ranks(5, 0.99)[1] is None  # 5 draws cannot bound q0.99 above


def test_exceedance_bound_is_one_minus_alpha_to_the_one_over_n_and_holds():
    for n in (16, 2048):
        assert exceedance_bound(0, n, 0.95) == 1 - 0.05 ** (1 / n)
    # with draws above the threshold: the one-sided Clopper-Pearson bound
    assert exceedance_bound(3, 100, 0.9) == pytest.approx(
        binomtest(3, 100, alternative="less").proportion_ci(0.9).high, rel=1e-12
    )
    # the share of the exponential above a sample maximum m is exp(-m); it exceeds p in alpha of
    # the repetitions
    m = np.random.default_rng(5).exponential(size=(REPS, N)).max(axis=1)
    p = exceedance_bound(0, N, 0.95)
    miss = np.mean(np.exp(-m) > p)
    assert 0.03 <= miss <= 0.07, miss


def test_kaplan_meier_band_with_censoring_at_tf():
    tf = 2.0
    x = np.random.default_rng(1).exponential(size=N)
    tau = np.where(x < tf, x, np.inf)
    c = kaplan_meier(tau, tf)
    S, lo, hi = (np.asarray(c[k]) for k in ("S", "lo", "hi"))
    assert np.all(np.diff(S) <= 0) and np.all(lo <= S) and np.all(S <= hi)
    assert S[0] == 1 and c["censored"] == int(np.sum(x >= tf)) > 0
    # censoring only at tf: the estimate is the empirical survival function
    t = np.array([0.1, 0.7, 1.5, 1.99])
    np.testing.assert_allclose(survival_at(c, t), (x[None, :] > t[:, None]).mean(axis=1))
    assert survival_at(c, tf) == pytest.approx(np.mean(x >= tf))
    # the band at the median is about 2 x 1.96 sqrt(1/4 / N) wide
    i = np.searchsorted(c["t"], np.log(2.0))
    assert 0.07 < hi[i] - lo[i] < 0.13
    # nothing censored: S reaches 0 and the band stays defined
    full = kaplan_meier(x, 100.0)
    assert full["S"][-1] == 0 and np.all(np.isfinite(full["hi"])) and full["hi"][-1] > 0


@pytest.mark.parametrize("bad", [0.0, 1.0, 1.5, -0.1, True, "high"])
def test_confidence_is_checked(bad):
    """By settle, before it samples or compiles anything (rsjax._checks.number_in)."""
    with pytest.raises(ValueError, match="^confidence:"):
        rsjax.settle(confidence=bad, count=8)
