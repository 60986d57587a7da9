"""What every subcommand shares on its way out: stdout (text or one JSON object), --out FILE
(a dataset or JSON, written atomically) and --plots DIR (figures in each --format)."""

from __future__ import annotations

import json
import os

from .._checks import writable


def emit(a, d: dict, lines: list) -> None:
    """One JSON object with --json, else the formatter's lines."""
    if a.json:
        print(json.dumps(d))
    else:
        for line in lines:
            print(line)


def check_destinations(a) -> None:
    """--out and --plots, checked before any work: a suffix the command can write and a place it
    can write to. (An error after hours of computing would lose them.)"""
    out = getattr(a, "out", None)
    kinds = getattr(a, "out_kinds", ())
    if out is not None:
        if not out.endswith(tuple(kinds)):
            raise ValueError(f"out: must end in {', '.join(kinds)}, got {out!r}")
        writable(out, "out")
    plots = getattr(a, "plots", None)
    if plots is not None:
        if os.path.exists(plots) and not os.path.isdir(plots):
            raise ValueError(f"plots: {plots!r} is a file, not a directory")
        writable(os.path.join(plots, "figure.png"), "plots")


def write_result(path, obj) -> None:
    """Write ``obj`` (an xarray Dataset, or a JSON-ready dict) to ``path`` atomically: under a
    temporary name, then renamed into place."""
    if path is None:
        return
    from .._sweep import write

    if path.endswith((".nc", ".zarr")):
        write(obj, path)
        return
    tmp = f"{path}.writing-{os.getpid()}"
    try:
        with open(tmp, "w") as f:
            json.dump(obj, f, indent=2)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def save_figures(out_dir, name, draw, formats=("png",), figsize=(7, 4), ncols=1) -> list:
    """Draw into a fresh Agg figure with ``draw(ax)`` and save it as out_dir/name.EXT for each
    format; returns the paths."""
    import matplotlib.pyplot as plt  # rsjax.cli.main has set MPLBACKEND=Agg unless the user chose one

    os.makedirs(out_dir, exist_ok=True)
    fig, ax = plt.subplots(1, ncols, figsize=figsize)
    try:
        draw(ax)
        fig.tight_layout()
        paths = []
        for ext in formats:
            path = os.path.join(out_dir, f"{name}.{ext}")
            fig.savefig(path, dpi=120)
            paths.append(path)
    finally:
        plt.close(fig)
    return paths
