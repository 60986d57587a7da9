"""The explorer's settings: one point of (k_u, k_v, M, T), the switch radius eps, the sampled initial
conditions (radius, count, measure, seed) and the run (tf, dt); their slider ranges, in one place;
and the same point written out as the Python call and the sweep TOML that reproduce it."""

from __future__ import annotations

import dataclasses
import json
from typing import Any

import numpy as np

from .. import _checks
from .._params import PAPER_VALUES

# the counts the count slider offers: powers of two, the sizes people pick for a sample
COUNTS = (64, 128, 256, 512, 1024, 2048, 4096)
# the initial-condition measures both settle and a sweep TOML can express (settle's "mixed" has no
# TOML spelling, so the copied snippet could not reproduce it)
MEASURES = ("sphere", "ball")


@dataclasses.dataclass(frozen=True)
class Slider:
    """One slider: its range, step and whether it moves on a log scale (then ``step`` is in
    decades). The slider offers a fixed list of exact values (values()), not a continuous range: a
    browser's slider snaps its value to its own float grid, so the paper's k_u = 3 would come back
    as 3.0199 from a log slider, and 1.5 from a float one as whatever its steps add up to."""

    lo: float
    hi: float
    step: float
    log: bool = False
    label: str = ""

    def values(self, extra=()) -> tuple:
        """The values offered, ascending: the grid (log-spaced values rounded to three digits, or
        lo + k step), with ``extra`` (values in range) among them exactly."""
        if self.log:
            n = int(round(np.log10(self.hi / self.lo) / self.step)) + 1
            grid = [float(f"{v:.3g}") for v in np.geomspace(self.lo, self.hi, n)]
        else:
            digits = max(0, -int(np.floor(np.log10(self.step))) + 1)
            n = int(round((self.hi - self.lo) / self.step)) + 1
            grid = [round(self.lo + k * self.step, digits) for k in range(n)]
        out = {label(v): v for v in grid}
        out.update({label(float(v)): float(v) for v in extra if self.lo <= v <= self.hi})
        return tuple(sorted(out.values()))

    def nearest(self, v: float) -> float:
        """The grid value nearest to ``v`` (in log distance on a log slider)."""
        vals = np.asarray(self.values())
        d = np.abs(np.log(vals / v)) if self.log else np.abs(vals - v)
        return float(vals[int(np.argmin(d))])


def label(v: float) -> str:
    """How a slider shows a value: four significant digits, so no two of its values look alike."""
    return f"{v:.4g}"


# The gains span 1.3 decades around the paper's (k_u, k_v) = (3, 4), wider than where the
# regulator converges by 600 s. Large gains make the closed loop stiff, and stiff lanes take the
# engine's careful path, which costs several times more per trajectory: the upper end stays where
# a move still answers in seconds.
SLIDERS = {
    "k_u": Slider(0.5, 10.0, 0.02, log=True, label="k_u"),
    "k_v": Slider(0.5, 10.0, 0.02, log=True, label="k_v"),
    "M": Slider(0.25, 3.0, 0.05, label="M"),
    "T": Slider(2.0, 12.0, 0.1, label="T [s]"),
    "eps": Slider(0.01, 0.2, 0.005, label="eps"),
    "radius": Slider(0.1, 2.0, 0.05, label="radius r"),
}


@dataclasses.dataclass(frozen=True)
class Settings:
    """What one answer of the explorer is computed from. ``rsjax.settle(eps, radius, count=count,
    seed=seed, measure=measure, params=rsjax.params(k_u, k_v, M, T), tf=tf, dt=dt, verify=False)``
    gives its statistics (python_call() writes that line)."""

    k_u: float = PAPER_VALUES["k_u"]
    k_v: float = PAPER_VALUES["k_v"]
    M: float = PAPER_VALUES["M"]
    T: float = PAPER_VALUES["T"]
    eps: float = PAPER_VALUES["eps"]
    radius: float = 1.0
    count: int = 256
    seed: int = 0
    measure: str = "sphere"
    tf: float = 600.0
    dt: float = 0.01

    def checked(self) -> Settings:
        """These settings with every value checked (ValueError naming the field), as floats."""
        vals: dict[str, Any] = {
            k: _checks.positive_scalar(k, getattr(self, k)) for k in ("k_u", "k_v", "M", "T", "eps")
        }
        vals["radius"] = _checks.positive_scalar("radius", self.radius)
        vals["count"] = _checks.integer("count", self.count)
        vals["seed"] = _checks.integer("seed", self.seed, minimum=0)
        vals["measure"] = _checks.choice("measure", self.measure, MEASURES)
        vals["tf"], vals["dt"] = _checks.times(self.tf, self.dt, vals["T"])
        return Settings(**vals)

    def replace(self, **changes) -> Settings:
        return dataclasses.replace(self, **changes).checked()

    @property
    def gains(self) -> tuple:
        """(k_u, k_v, M, T): what the Floquet rates depend on."""
        return (self.k_u, self.k_v, self.M, self.T)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    def python_call(self) -> str:
        """The rsjax calls that compute these statistics and the Floquet rate outside the explorer."""
        p = f"rsjax.params(k_u={self.k_u!r}, k_v={self.k_v!r}, M={self.M!r}, T={self.T!r})"
        return (
            "import rsjax\n"
            f"p = {p}\n"
            f"s = rsjax.settle({self.eps!r}, {self.radius!r}, count={self.count}, seed={self.seed}, "
            f"measure={self.measure!r}, params=p, tf={self.tf!r}, dt={self.dt!r}, verify=False)\n"
            "f = rsjax.floquet(p)\n"
            "print(s.summary(), f, sep='\\n')\n"
        )

    def toml(self) -> str:
        """A sweep config (rsjax sweep FILE, or rsjax.load_config) of this one point on the same
        initial conditions; widen any [grid] entry to a {start, stop, num} range to sweep it."""
        return (
            "# rsjax sweep explore.toml: the explorer's point as a sweep\n"
            "[grid]\n"
            f"k_u = {self.k_u!r}\n"
            f"k_v = {self.k_v!r}\n"
            f"M = {self.M!r}\n"
            f"T = {self.T!r}\n\n"
            "[initial_conditions]\n"
            f'kind = "{self.measure}"\n'
            f"radius = {self.radius!r}\n"
            f"count = {self.count}\n"
            f"seed = {self.seed}\n\n"
            "[run]\n"
            f"eps = {self.eps!r}\n"
            f"tf = {self.tf!r}\n"
            f"dt = {self.dt!r}\n\n"
            "[output]\n"
            'path = "out/sweeps/explore.nc"\n'
        )
