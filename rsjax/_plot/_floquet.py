"""Figures of Floquet data (rsjax.floquet)."""

from __future__ import annotations

import numpy as np


def plot_multipliers(f, ax=None):
    """Every setting's five multipliers in the complex plane, the unit circle, and rho's circle
    where there is one setting."""
    import matplotlib.pyplot as plt

    if ax is None:
        ax = plt.subplots(figsize=(5, 5))[1]
    th = np.linspace(0, 2 * np.pi, 361)
    ax.plot(np.cos(th), np.sin(th), "k-", lw=0.8, label="|mu| = 1")
    m = np.asarray(f.multipliers).reshape(-1)
    ax.plot(np.real(m), np.imag(m), "o", ms=4, mfc="none", label="multipliers")
    if f.spectral_radius.size == 1 and np.isfinite(f.spectral_radius).all():
        rho = float(np.asarray(f.spectral_radius).reshape(-1)[0])
        ax.plot(rho * np.cos(th), rho * np.sin(th), "r:", lw=0.8, label=f"rho = {rho:.6f}")
    ax.set_xlabel("Re mu [1]")
    ax.set_ylabel("Im mu [1]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(
        f"Floquet multipliers ({f.spectral_radius.size} setting{'s' if f.spectral_radius.size != 1 else ''})",
        fontsize=9,
    )
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    return ax.figure
