"""Figures of T(eps, r): the settle surface (rsjax.settle_surface)."""

from __future__ import annotations

import numpy as np


def plot_surface(surf, ax=None):
    """T(eps, r) lower bounds against r, one line per eps, with the Floquet prediction dashed."""
    import matplotlib.pyplot as plt

    if ax is None:
        ax = plt.subplots(figsize=(7, 4))[1]
    beyond = surf.beyond_tf > 0
    for i, e in enumerate(surf.eps):
        # a point where some draws had not converged by tf has no finite worst case: it is drawn
        # as an upward triangle at tf (T > tf), not joined to the line
        t = np.where(beyond[i], np.nan, surf.T_estimate[i])
        (line,) = ax.plot(surf.r, t, "o-", label=f"eps={e:g}, sampled")
        if beyond[i].any():
            ax.plot(
                surf.r[beyond[i]],
                np.full(int(beyond[i].sum()), surf.tf),
                "^",
                color=line.get_color(),
                label=f"eps={e:g}: T > tf = {surf.tf:g} s (not all converged)",
            )
        ax.plot(surf.r, surf.floquet_prediction[i], "--", color=line.get_color(), label=f"eps={e:g}, Floquet")
    ax.set_xlabel("r = |x^(0)| bound [1]")
    ax.set_ylabel("T(eps, r) [s]")
    ax.set_title(f"Settling time; Floquet rho = {surf.spectral_radius:.5f}")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    return ax.figure


def plot_survival(res, ax=None):
    """The Kaplan-Meier survival curve P(tau > t) with its pointwise band, the order-statistic
    intervals of the quantiles q < 1, and T_estimate, a lower bound (no interval)."""
    import matplotlib.pyplot as plt

    if ax is None:
        ax = plt.subplots(figsize=(7, 4))[1]
    c = res.survival_curve
    floor = 0.5 / max(res.samples, 1)  # a log axis has no 0: the band's zeros are drawn here
    ax.step(c["t"], np.maximum(c["S"], floor), where="post", label="P(tau > t), Kaplan-Meier")
    ax.fill_between(
        c["t"],
        np.maximum(c["lo"], floor),
        np.maximum(c["hi"], floor),
        step="post",
        alpha=0.25,
        label=f"{res.confidence:.0%} pointwise band",
    )
    for q, v in res.quantiles.items():
        if float(q) < 1 and v["value"] is not None:
            lo = v["ci_low"] if v["ci_low"] is not None else v["value"]
            hi = v["ci_high"] if v["ci_high"] is not None else res.tf
            ax.plot([lo, hi], [1 - float(q)] * 2, "-", color="gray", lw=3, alpha=0.7)
            ax.plot(v["value"], 1 - float(q), "|", color="k", ms=10)
            ax.text(v["value"], (1 - float(q)) * 1.15, f"q{float(q):g}", fontsize=7, ha="center")
    if res.beyond_tf > 0:  # T(eps, r) > tf: the curve has not reached 0 by tf, no worst case is drawn
        ax.axvline(
            res.tf,
            color="k",
            lw=1,
            ls="--",
            label=f"T(eps, r) > tf = {res.tf:g} s: {res.beyond_tf:.1%} not converged by tf",
        )
    elif res.T_estimate is not None:
        ax.axvline(
            res.T_estimate, color="k", lw=1, label=f"max found {res.T_estimate:.1f} s (lower bound of T)"
        )
    ax.set_xlabel("t [s]")
    ax.set_ylabel("P(tau > t) [1]")
    ax.set_title(
        f"Survival of the hitting time, eps={res.eps:g}, r={res.r:g}, {res.samples} draws ({res.measure})",
        fontsize=9,
    )
    # the tail is what T(eps, r) is about: on a log scale it stays visible down to 1 / samples
    ax.set_yscale("log")
    ax.set_ylim(floor * 0.8, 1.5)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    return ax.figure
