"""The paper's figures of one stored Solution: Figures 1-3 and |x^(t)| against eps, one file per
format (rsjax paper, rsjax.cli._paper, runs Section IV and draws them with this)."""

from __future__ import annotations

import os

from .._checks import choice

FIGURES = {"state": "fig1_state", "controls": "fig2_velocities", "path": "fig3_displacement", "norm": "norm"}
FORMATS = ("png", "pdf", "svg")


def check_formats(formats) -> None:
    """Each of ``formats`` one of FORMATS (a ValueError naming the first that is not)."""
    for ext in formats:
        choice("format", ext, FORMATS)


def save_figures(sol, out_dir: str, formats=("png",)) -> list:
    """Figures 1-3 and |x^(t)| of ``sol`` (its first trajectory) written into ``out_dir`` as
    FIGURES[kind].<ext> for each format; returns the paths. Uses matplotlib's current backend."""
    import matplotlib.pyplot as plt

    check_formats(formats)
    paths = []
    for kind, name in FIGURES.items():
        fig, ax = plt.subplots(figsize=(7, 4))
        sol.plot(kind, ax=ax)
        fig.tight_layout()
        for ext in formats:
            path = os.path.join(out_dir, f"{name}.{ext}")
            fig.savefig(path, dpi=120)
            paths.append(path)
        plt.close(fig)
    return paths
