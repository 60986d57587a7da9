"""Figures of T(eps, r): the settle surface (rsjax.settle_surface)."""

from __future__ import annotations


def plot_surface(surf, ax=None):
    """T(eps, r) lower bounds against r, one line per eps, with the Floquet prediction dashed."""
    import matplotlib.pyplot as plt

    if ax is None:
        ax = plt.subplots(figsize=(7, 4))[1]
    for i, e in enumerate(surf["eps"]):
        line, = ax.plot(surf["r"], surf["T_estimate"][i], "o-", label=f"eps={e:g}, sampled")
        ax.plot(surf["r"], surf["floquet_prediction"][i], "--", color=line.get_color(),
                label=f"eps={e:g}, Floquet")
    ax.set_xlabel("r = |x(0)| bound")
    ax.set_ylabel("T(eps, r) [s]")
    ax.set_title(f"Settling time; Floquet rho = {surf['spectral_radius']:.5f}")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    return ax
