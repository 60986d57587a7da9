# pyright: basic
"""landscape(): a landscape in one call, from grids given as arguments; the Landscape result (the
Dataset and its best point); and the overrides the CLI applies to a shipped sweep TOML (``--count``,
``--set grid.k_u.num=4``).

landscape() builds the same SweepConfig a TOML file would (its keys are the TOML's, see the docs'
"Sweep configuration" page) and runs it with rsjax.run_sweep, in memory unless a ``store`` (to
resume) or an ``output`` (to keep) is named: nothing is written anywhere else.
"""

from __future__ import annotations

import collections.abc
import dataclasses
import os
import tomllib
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import xarray as xr

    from ._sweep import SweepConfig

from ._ics import MEASURE
from ._options import DT, TF
from ._params import PAPER_VALUES
from ._precision import scoped


@dataclasses.dataclass(frozen=True, eq=False)
class Landscape:
    """A landscape (rsjax.landscape, or rsjax.run_sweep's Dataset wrapped): ``dataset``, the xarray
    Dataset over (k_u, k_v, M, T) (and "ic" for the per-trajectory variables), with every per-point
    summary (hitting_time_max, its exceedance bound, q90 and its interval, peak_control_max,
    near_miss_count, floquet_rho...) and the config in its attributes; ``best``, rsjax.best_point's
    dict (the smallest worst-case hitting time, under ``peak_control_bound`` where the config has
    one, and its runner-up); ``config``, the validated SweepConfig. ``land["hitting_time_max"]``
    is ``land.dataset["hitting_time_max"]``."""

    dataset: xr.Dataset
    best: dict
    config: SweepConfig | None

    @classmethod
    def from_dataset(cls, ds, peak_control_bound: float | None = None) -> Landscape:
        """Wrap a landscape Dataset (run_sweep's, or one read back with xarray); the bound defaults
        to its config's ``run.peak_control_bound``."""
        import json

        from ._sweep import SweepConfig, best_point

        raw = json.loads(ds.attrs["config"]) if "config" in ds.attrs else None
        cfg = SweepConfig.from_dict(raw) if raw is not None else None
        if peak_control_bound is None and cfg is not None:
            peak_control_bound = cfg["run"].get("peak_control_bound")
        return cls(ds, best_point(ds, peak_control_bound), cfg)

    def __getitem__(self, name):
        return self.dataset[name]

    @property
    def sizes(self):
        return self.dataset.sizes

    def summary(self):
        """The grid, the best point and its statistics as a dict (``best`` with ``grid`` and
        ``initial_conditions``) that prints as ``rsjax sweep``'s text (rsjax.Summary)."""
        from ._summary import Summary, landscape_lines
        from ._sweep import GRID_KEYS

        ds = self.dataset
        data = {
            "grid": {k: int(ds.sizes[k]) for k in GRID_KEYS},
            "initial_conditions": int(ds.sizes["ic"]),
            "elapsed_s": ds.attrs.get("elapsed_s"),
            "best": self.best,
        }
        return Summary(data, landscape_lines(ds, self.best))

    def _head(self) -> str:
        from ._sweep import GRID_KEYS

        grid = " x ".join(str(self.dataset.sizes[k]) for k in GRID_KEYS)
        return f"(k_u, k_v, M, T) = {grid}, {self.dataset.sizes['ic']} ICs, {self.step}"

    @property
    def step(self) -> str:
        """The step the landscape ran at, as its repr names it: ``tol 0.001 s`` (each
        trajectory's adaptive steps, certified to tol) or ``dt 0.01 s`` (the fixed step)."""
        import json

        raw = self.dataset.attrs.get("config")
        run = (json.loads(raw) if raw else {}).get("run", {})
        if run.get("tol") is not None:
            return f"tol {float(run['tol']):g} s"
        if run.get("dt") is not None:
            return f"dt {float(run['dt']):g} s"
        return "step not recorded"

    def __repr__(self) -> str:
        from ._summary import short_repr

        return short_repr("Landscape", self._head(), self.summary().lines)

    def _repr_html_(self) -> str:
        from ._summary import html_repr

        return html_repr("Landscape", self._head(), self.summary().lines) + self.dataset._repr_html_()

    def plot(self, axes=None, *, out_dir: str | None = None, formats=("png",)):
        """A matplotlib Figure of this landscape's worst-case hitting time: against the grid axis
        that varies where one does, else a heatmap over a pair of varying axes (facets over the
        others), each cell centred on its grid value in the axis's own scale (log-spaced gains on
        a log axis); the paper's point and the best point marked.

        axes: which figure, a pair of varying grid axes such as ("k_u", "k_v") (or the one
            varying axis' name); default the first pair in (k_u, k_v, M, T) order.
        out_dir: also write every figure of the landscape into this folder (created if need be),
            once per format in ``formats`` (png, pdf, svg), as rsjax.plot_landscape does.
            Nothing is written without it.

        A folder given in place of ``axes`` (the former ``plot(out_dir)``) still writes the
        figures and returns their paths, with a DeprecationWarning."""
        import warnings

        from ._plot._landscape import draw_landscape, figure_axes, landscape_figures
        from ._plot._paper import check_formats
        from ._sweep._dataset import CONFIDENCE, QUANTILE

        wanted = _figure_axes(axes, figure_axes(self.dataset))
        if wanted is None:  # plot(out_dir): the former call
            warnings.warn(
                "Landscape.plot(out_dir) is deprecated: plot(out_dir=...) writes the figures and "
                "returns the Figure; rsjax.plot_landscape(land.dataset, out_dir) returns the paths",
                DeprecationWarning,
                stacklevel=2,
            )
            return draw_landscape(self.dataset, str(axes), self.best, (QUANTILE, CONFIDENCE), formats)
        check_formats(formats)
        if out_dir is not None:
            draw_landscape(self.dataset, out_dir, self.best, (QUANTILE, CONFIDENCE), formats)
        ((_, fig),) = landscape_figures(self.dataset, self.best, (QUANTILE, CONFIDENCE), only=wanted)
        return fig


def _figure_axes(axes, offered: list) -> tuple | None:
    """The figure's grid axes (one of ``offered``, rsjax._plot._landscape.figure_axes) that
    ``axes`` picks: None for the first, a grid axis name, or a pair of them in either order; None
    back where ``axes`` is a string that is no grid axis (a folder: the former plot(out_dir)). A
    ValueError names the figures there are otherwise."""
    from ._sweep import GRID_KEYS

    if axes is None:
        return offered[0]
    if isinstance(axes, (str, os.PathLike)) and str(axes) not in GRID_KEYS:
        return None
    # a path that names a grid axis is that axis, as the test above has it (tuple() of a path raised)
    pick = (str(axes),) if isinstance(axes, (str, os.PathLike)) else tuple(axes)
    for order in (pick, pick[::-1]):
        if order in offered:
            return order
    if len(pick) == 1 and len(offered[0]) == 2:  # one axis of a heatmap: the first figure with it
        with_it = [a for a in offered if pick[0] in a]
        if with_it:
            return with_it[0]
    raise ValueError(f"axes: this landscape's figures are over {', '.join(map(str, offered))}; got {axes!r}")


def _grid_spec(name, value):
    """A grid axis as the TOML has it: a number, a list of numbers, or {start, stop, num, log}."""
    if value is None:
        return PAPER_VALUES[name]
    if isinstance(value, collections.abc.Mapping):
        return dict(value)
    a = np.asarray(value, dtype=float) if not isinstance(value, (int, float)) else value
    return a.tolist() if isinstance(a, np.ndarray) else a


@scoped  # float64 inside, whatever the caller's JAX (rsjax._precision)
def landscape(
    k_u=None,
    k_v=None,
    M=None,
    T=None,
    *,
    count: int = 64,
    radius: float = 1.0,
    seed: int = 0,
    measure: str = MEASURE,
    ics: str | None = None,
    eps: float = PAPER_VALUES["eps"],
    tf: float = TF,
    dt: float | None = None,
    tol: float | None = None,
    dtype: str = "float64",
    floquet: bool = True,
    peak_control_bound: float | None = None,
    near_miss_margin: float | None = None,
    chunk_size: int | None = None,
    store: str | None = None,
    output: str | None = None,
    overwrite: bool = False,
    executor: str = "local",
    workers: int | None = None,
    scheduler: str | None = None,
    progress: bool = False,
    **renamed,
) -> Landscape:
    """The worst-case hitting time (and every per-point statistic) over a grid of (k_u, k_v, M, T),
    each IC set evaluated at every point: rsjax.run_sweep on the config these arguments make.

    k_u, k_v, M, T: each a number, a sequence of numbers, or ``dict(start=, stop=, num=, log=False)``
        (the TOML's three forms); default the paper's value (18).
    count, radius, seed, measure ("sphere", "ball" or "mixed", as in rsjax.settle): the seeded
        initial conditions (the TOML's [initial_conditions] count, radius, seed and kind); ``ics``:
        a .npy or .csv file of them instead (kind "file"). ``kind=`` is accepted for ``measure``
        with a DeprecationWarning.
    eps, tf, dt (default 0.01) or tol, dtype, floquet, peak_control_bound, near_miss_margin,
        chunk_size: the TOML's [run] keys, same defaults.
    store: a chunk store (Zarr directory) to make the run resumable; none by default, and the run
        is in memory. output: also write the Dataset there (.nc or .zarr, atomically, at the end);
        it adds no store (unlike rsjax sweep, whose store defaults to beside its output). Nothing
        else is written.
    progress: a tqdm bar over the chunks on stderr.

    Returns a Landscape: ``.dataset`` (the same Dataset as ``rsjax sweep`` writes for the
    equivalent TOML), ``.best`` (rsjax.best_point), ``summary()``, ``plot(out_dir)``.
    """
    from . import _checks
    from ._sweep import SweepConfig, run_sweep, write
    from ._sweep._config import output_path

    measure = _renamed_measure(renamed, measure)
    ic: dict = (
        {"kind": "file", "path": os.path.abspath(ics)}
        if ics is not None
        else {"kind": measure, "radius": radius, "count": count, "seed": seed}
    )
    if ics is not None:
        ic["seed"] = seed
    run = {"eps": eps, "tf": tf, "dtype": dtype, "floquet": floquet}
    if tol is not None:
        run["tol"] = tol
    if dt is not None or tol is None:
        run["dt"] = DT if dt is None else dt
    for key, value in (
        ("peak_control_bound", peak_control_bound),
        ("near_miss_margin", near_miss_margin),
        ("chunk_size", chunk_size),
    ):
        if value is not None:
            run[key] = value
    raw = {
        "grid": {k: _grid_spec(k, v) for k, v in zip(("k_u", "k_v", "M", "T"), (k_u, k_v, M, T))},
        "initial_conditions": ic,
        "run": run,
    }
    if output is not None:
        raw["output"] = {"path": output}
    cfg = SweepConfig.from_dict(raw)
    if output is not None:  # checked before any work, as run_sweep checks its own
        _checks.writable(output_path(output, "output"), "output")
    ds = run_sweep(
        cfg,
        store=store,
        executor=executor,
        workers=workers,
        scheduler=scheduler,
        overwrite=overwrite,
        progress=progress,
    )
    if output is not None:
        write(ds, output)
    return Landscape.from_dataset(ds, cfg["run"].get("peak_control_bound"))


def _renamed_measure(renamed: dict, measure: str) -> str:
    """landscape's former keyword ``kind=`` (now ``measure=``, as settle and explore name it)."""
    import warnings

    if "kind" in renamed:
        warnings.warn(
            "landscape(kind=) is deprecated: use measure= (as settle, settle_surface and explore)",
            DeprecationWarning,
            stacklevel=3,
        )
        measure = renamed.pop("kind")
    if renamed:
        raise TypeError(f"landscape() got an unexpected keyword argument {next(iter(renamed))!r}")
    return measure


# ---- the CLI's overrides of a sweep TOML ------------------------------------------------------


def _toml_value(text: str):
    """``4`` -> 4, ``[1, 2]`` -> [1.0, 2.0], ``true`` -> True, ``"x.nc"`` or x.nc -> "x.nc"."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def override(raw: dict, assignments=(), count: int | None = None) -> dict:
    """A copy of a sweep config dict (the TOML's shape) with ``KEY=VALUE`` assignments applied:
    ``grid.k_u.num=4`` (a key inside a {start, stop, num} axis), ``grid.M=[1, 2]``, ``run.tf=300``,
    ``initial_conditions.count=16``; ``count`` is initial_conditions.count. VALUE is read as a TOML
    value (a bare word as a string). Each error names the key."""
    out = {k: (dict(v) if isinstance(v, collections.abc.Mapping) else v) for k, v in raw.items()}
    pairs = [(a.split("=", 1) if "=" in a else (a, None)) for a in assignments]
    if count is not None:
        pairs.append(("initial_conditions.count", count))
    for key, value in pairs:
        if value is None:
            raise ValueError(f"set: expected KEY=VALUE (e.g. grid.k_u.num=4), got {key!r}")
        key = key.strip()
        parts = key.split(".")
        if len(parts) not in (2, 3) or not all(parts):
            raise ValueError(f"set: {key!r} is not SECTION.KEY or grid.AXIS.FIELD (e.g. grid.k_u.num=4)")
        v = _toml_value(value.strip()) if isinstance(value, str) else value
        section = out.setdefault(parts[0], {})
        if not isinstance(section, collections.abc.Mapping):
            raise ValueError(f"{parts[0]}: must be a table")
        section = out[parts[0]] = dict(section)
        if len(parts) == 2:
            section[parts[1]] = v
            continue
        if parts[0] != "grid":
            raise ValueError(f"{key}: only a grid axis has fields (grid.AXIS.start, stop, num, log)")
        axis = section.get(parts[1])
        if not isinstance(axis, collections.abc.Mapping):
            raise ValueError(
                f"{key}: grid.{parts[1]} is {axis!r} in the config, not a "
                "{start, stop, num} range; set the whole axis (grid."
                f"{parts[1]}=[...]) instead"
            )
        section[parts[1]] = {**axis, parts[2]: v}
    return _one_step_choice(out, {k.strip() for k, _ in pairs})


def _one_step_choice(out: dict, keys: set) -> dict:
    """``--set run.tol=X`` on a config that fixes run.dt (as every shipped sweep does) replaces the
    step choice, and ``--set run.dt=X`` a config's run.tol: the key set wins over the file's. Both
    set at once is still refused, naming them (SweepConfig)."""
    run = out.get("run")
    if not isinstance(run, collections.abc.Mapping):
        return out
    for given, other in (("run.tol", "dt"), ("run.dt", "tol")):
        if given in keys and f"run.{other}" not in keys and other in run:
            out["run"] = {k: v for k, v in run.items() if k != other}
    return out


def configure(path: str, assignments=(), count: int | None = None):
    """Read a sweep TOML, apply ``override`` and validate (SweepConfig), relative IC file paths
    taken from the TOML's directory."""
    from ._sweep import SweepConfig
    from ._sweep._config import read_toml

    return SweepConfig.from_dict(
        override(read_toml(path), assignments, count), base=os.path.dirname(os.path.abspath(path))
    )
