"""Distribution-free statistics of hitting times, from scipy.stats: the Kaplan-Meier survival curve
with right-censoring at the horizon, order-statistic (binomial) confidence intervals of quantiles,
and the exceedance bound that a sample maximum supports.

A trajectory that did not converge within tf is right-censored at tf: its hitting time exceeds tf,
by an unknown amount (tau = inf in the arrays here). A failed one (a numerical failure) is counted
the same way, which is conservative for every upper-tail statement. There is no interval on the
maximum: the sample maximum only bounds the worst case from below, and what the sample size does
support is the exceedance statement (exceedance_bound).
"""

from __future__ import annotations

import warnings

import numpy as np


def alpha_of(confidence: float) -> float:
    """1 - confidence, without the binary round-off of the subtraction (0.95 gives 0.05 exactly)."""
    return round(1.0 - float(confidence), 12)


def order_statistic_ranks(n: int, q: float, confidence: float = 0.95) -> tuple:
    """0-based ranks (lo, hi) of the order statistics X_(lo+1) <= X_(hi+1) that cover the q-quantile
    of any continuous distribution with probability >= confidence, from n iid draws: the binomial
    interval of scipy.stats.quantile_test, inverted (applied to the ranks 0..n-1, so the ranks, not
    the data, come back and any array of samples can be indexed with them). A side that no order
    statistic can give at this n is None (the interval is unbounded there)."""
    from scipy.stats import quantile_test

    ci = quantile_test(np.arange(n, dtype=float), p=q).confidence_interval(confidence)
    return tuple(None if not np.isfinite(v) else int(v) for v in (ci.low, ci.high))


def quantile_interval(tau: np.ndarray, q: float, confidence: float = 0.95) -> dict:
    """The q-quantile of the hitting times ``tau`` (inf: censored at tf) and its order-statistic
    confidence interval. A value or an end that falls on a censored draw is None: it lies beyond tf."""
    srt = np.sort(np.asarray(tau, dtype=float))
    n = srt.size
    fin = lambda v: float(v) if np.isfinite(v) else None  # noqa: E731
    val = srt[min(n - 1, max(0, int(np.ceil(q * n)) - 1))]  # numpy's inverted_cdf quantile
    lo, hi = order_statistic_ranks(n, q, confidence)
    return {
        "value": fin(val),
        "ci_low": None if lo is None else fin(srt[lo]),
        "ci_high": None if hi is None else fin(srt[hi]),
        "confidence": confidence,
        "method": "order statistics (binomial, distribution-free)",
    }


def exceedance_bound(exceeding: int, n: int, confidence: float = 0.95) -> float:
    """With confidence ``confidence``, the share of the sampled measure whose hitting time exceeds a
    threshold is below this, given that ``exceeding`` of ``n`` iid draws exceeded it: the one-sided
    Clopper-Pearson bound (scipy.stats.binomtest). With none exceeding, as for the sample maximum,
    it is 1 - alpha^(1/n), alpha = 1 - confidence."""
    from scipy.stats import binomtest

    if exceeding == 0:  # the closed form, exactly (binomtest finds the same root numerically)
        return float(1.0 - alpha_of(confidence) ** (1.0 / n))
    return float(
        binomtest(int(exceeding), int(n), alternative="less").proportion_ci(confidence_level=confidence).high
    )


def kaplan_meier(tau: np.ndarray, tf: float, confidence: float = 0.95) -> dict:
    """P(tau > t), the Kaplan-Meier estimate (scipy.stats.ecdf on CensoredData; draws with tau = inf
    are right-censored at tf) with its pointwise ``confidence`` band (log-log, which stays inside
    [0, 1]), as lists {t, S, lo, hi}: S holds from t[i] up to t[i+1], starting at t = 0 with S = 1.
    Where the log-log band is undefined (S = 0 after the last event, possible only when nothing is
    censored), the exact binomial bound for no survivor of n is used: censoring is only at tf, after
    every event, so S(t) is a plain binomial proportion of the n draws there."""
    from scipy.stats import CensoredData, ecdf

    tau = np.asarray(tau, dtype=float)
    hit = tau[np.isfinite(tau)]
    n = tau.size
    if hit.size == 0:
        return {
            "t": [0.0, float(tf)],
            "S": [1.0, 1.0],
            "lo": [1.0, float(1 - exceedance_bound(0, n, confidence))],
            "hi": [1.0, 1.0],
            "confidence": confidence,
            "censored_at": float(tf),
            "censored": int(n),
        }
    data = CensoredData(uncensored=hit, right=np.full(n - hit.size, float(tf)))
    sf = ecdf(data).sf
    with warnings.catch_warnings():  # undefined at S = 0: filled in below
        warnings.filterwarnings("ignore", message="The confidence interval is undefined")
        band = sf.confidence_interval(confidence, method="log-log")
    t = np.concatenate([[0.0], sf.quantiles])
    S = np.concatenate([[1.0], sf.probabilities])
    lo = np.concatenate([[1.0], band.low.probabilities])
    hi = np.concatenate([[1.0], band.high.probabilities])
    zero = ~np.isfinite(hi) | ~np.isfinite(lo)
    if zero.any():
        alpha = 1.0 - confidence
        lo[zero] = np.where(S[zero] == 0, 0.0, lo[zero])
        hi[zero] = np.where(S[zero] == 0, 1.0 - (alpha / 2) ** (1.0 / n), hi[zero])
    lo, hi = np.minimum(lo, S), np.maximum(hi, S)
    return {
        "t": t.tolist(),
        "S": S.tolist(),
        "lo": lo.tolist(),
        "hi": hi.tolist(),
        "confidence": confidence,
        "censored_at": float(tf),
        "censored": int(n - hit.size),
    }


def survival_at(curve: dict, t) -> np.ndarray:
    """The step function of a kaplan_meier curve (S, or any of its columns) evaluated at t."""
    t = np.asarray(t, dtype=float)
    i = np.searchsorted(np.asarray(curve["t"]), t, side="right") - 1
    return np.asarray(curve["S"])[np.clip(i, 0, None)]
