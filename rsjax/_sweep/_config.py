"""A sweep's configuration: the TOML schema, its validation into a SweepConfig, the initial conditions
and the key that says what the stored numbers depend on."""

from __future__ import annotations

import collections.abc
import dataclasses
import datetime
import hashlib
import json
import os
import tomllib

import numpy as np

from .. import _checks
from .._ics import MAX_SAMPLES, MEASURE, load_ics, sample_ics
from .._options import DT, DTYPES, TF, Options
from .._params import GAINS, PAPER_VALUES

GRID_KEYS = GAINS
SCHEMA = {
    "grid": {"k_u", "k_v", "M", "T"},
    "initial_conditions": {"kind", "radius", "count", "seed", "path"},
    "run": {
        "eps",
        "tf",
        "dt",
        "tol",
        "dtype",
        "floquet",
        "peak_control_bound",
        "chunk_size",
        "near_miss_margin",
    },
    "output": {"path"},
}
DEFAULT_CHUNK_SIZE = 4096
KINDS = ("sphere", "ball", "file")


def _grid_values(name, spec) -> np.ndarray:
    key = f"grid.{name}"
    if isinstance(spec, dict):
        extra = set(spec) - {"start", "stop", "num", "log"}
        if extra:
            raise ValueError(f"{key}.{min(extra)}: unknown key (use start, stop, num, log)")
        for k in ("start", "stop", "num"):
            if k not in spec:
                raise ValueError(f"{key}.{k}: missing")
        num = _checks.integer(f"{key}.num", spec["num"])
        lo = _checks.positive_scalar(f"{key}.start", spec["start"])
        hi = _checks.positive_scalar(f"{key}.stop", spec["stop"])
        log = _checks.boolean(f"{key}.log", spec.get("log", False))
        vals = np.geomspace(lo, hi, num) if log else np.linspace(lo, hi, num)
    else:
        if isinstance(spec, list) and any(isinstance(v, (list, dict)) for v in spec):
            raise ValueError(f"{key}: must be a number or a flat list of numbers, got {spec!r}")
        vals = _checks.real(key, spec).reshape(-1)
    if vals.size == 0:
        raise ValueError(f"{key}: is empty")
    return _checks.positive(key, vals)


def read_toml(path) -> dict:
    """The raw dict of a sweep TOML file; a file that cannot be read, or is not UTF-8 TOML, is one
    ValueError naming it."""
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except OSError as e:
        raise ValueError(f"config: cannot read {path!r}: {e.strerror}") from None
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"config: {path!r} is not valid TOML: {e}") from None
    except UnicodeDecodeError as e:  # binary, UTF-16, Latin-1: TOML is UTF-8
        raise ValueError(
            f"config: {path!r} is not a UTF-8 text file, as TOML must be (byte "
            f"{e.start} is {e.object[e.start : e.start + 1]!r})"
        ) from None


@dataclasses.dataclass(frozen=True)
class SweepConfig(collections.abc.Mapping):
    """A validated sweep configuration: the four TOML sections, normalised (defaults filled in,
    grids expanded to lists of values, a file path made absolute). Read-only; it is also a mapping
    of its sections (``cfg["run"]["tf"]``), as the TOML is. Build one with ``from_toml(path)`` or
    ``from_dict(raw)``; every error names the key ("run.tf: ...")."""

    grid: dict
    initial_conditions: dict
    run: dict
    output: dict

    @classmethod
    def from_toml(cls, path) -> SweepConfig:
        return cls.from_dict(read_toml(path), base=os.path.dirname(os.path.abspath(path)))

    @classmethod
    def from_dict(cls, raw, base: str = ".") -> SweepConfig:
        """Validate a dict in the TOML's shape (a SweepConfig passes through); relative IC file
        paths are taken from ``base``."""
        if isinstance(raw, SweepConfig):
            return raw
        if not isinstance(raw, collections.abc.Mapping):
            raise ValueError(f"config: expected a mapping of TOML sections, got {type(raw).__name__}")
        return cls(**_normalise(raw, base))

    def __getitem__(self, section):
        if section not in SCHEMA:
            raise KeyError(section)
        return getattr(self, section)

    def __iter__(self):
        return iter(SCHEMA)

    def __len__(self):
        return len(SCHEMA)

    def to_dict(self) -> dict:
        """A plain, JSON-ready copy."""
        return json.loads(json.dumps({k: getattr(self, k) for k in SCHEMA}))

    def replace(self, **sections) -> SweepConfig:
        """A new config with some sections' keys changed, validated again, e.g.
        ``cfg.replace(output={"path": "x.zarr"})``."""
        raw = self.to_dict()
        for name, table in sections.items():
            if name not in SCHEMA:
                raise ValueError(f"{name}: unknown section (expected {', '.join(SCHEMA)})")
            raw[name] = {**raw[name], **table}
        return SweepConfig.from_dict(raw)


def load_config(path) -> SweepConfig:
    """Read and validate a sweep TOML file (SweepConfig.from_toml)."""
    return SweepConfig.from_toml(path)


def normalise(raw, base: str = ".") -> SweepConfig:
    """Validate a config dict in the TOML's shape (SweepConfig.from_dict)."""
    return SweepConfig.from_dict(raw, base)


def _initial_conditions_section(given_ic: dict, base: str) -> dict:
    """[initial_conditions] validated: kind, seed, and radius and count (sampled) or a path (a
    file, taken from ``base``), in that order."""
    kind = _checks.choice("initial_conditions.kind", given_ic.get("kind", MEASURE), KINDS)
    ic = {
        "kind": kind,
        "seed": _checks.integer("initial_conditions.seed", given_ic.get("seed", 0), minimum=0),
    }
    if kind == "file":
        for k in ("radius", "count"):
            if k in given_ic:
                raise ValueError(
                    f'initial_conditions.{k}: not used with kind = "file" (the file '
                    "holds the initial conditions)"
                )
        if "path" not in given_ic:
            raise ValueError('initial_conditions.path: required when kind = "file"')
        if not isinstance(given_ic["path"], str):
            raise ValueError(f"initial_conditions.path: must be a string, got {given_ic['path']!r}")
        ic["path"] = os.path.join(base, given_ic["path"])
    else:
        if "path" in given_ic:
            raise ValueError(f'initial_conditions.path: only with kind = "file" (kind is {kind!r})')
        ic["radius"] = _checks.positive_scalar("initial_conditions.radius", given_ic.get("radius", 1.0))
        ic["count"] = _checks.integer(
            "initial_conditions.count", given_ic.get("count", 64), maximum=MAX_SAMPLES
        )
    return {k: ic[k] for k in ("kind", "radius", "count", "seed", "path") if k in ic}


def _normalise(raw, base: str) -> dict:
    for section, table in raw.items():
        if section not in SCHEMA:
            raise ValueError(f"{section}: unknown section (expected {', '.join(SCHEMA)})")
        if not isinstance(table, collections.abc.Mapping):
            raise ValueError(f"{section}: must be a table")
        for key, v in table.items():
            if key not in SCHEMA[section]:
                raise ValueError(f"{section}.{key}: unknown key")
            if isinstance(v, (datetime.date, datetime.time)):
                raise ValueError(f"{section}.{key}: a TOML date or time is not accepted here, got {v}")
    g = raw.get("grid", {})
    grid = {k: _grid_values(k, g.get(k, PAPER_VALUES[k])).tolist() for k in GRID_KEYS}
    ic = _initial_conditions_section(dict(raw.get("initial_conditions", {})), base)
    # a None is a key left unset: a validated config (its JSON in a Dataset's attributes too) holds
    # run.dt = None when tol chooses the step, and reads back as it was written
    given = {k: v for k, v in dict(raw.get("run", {})).items() if v is not None}
    if "tol" in given and "dt" in given:
        raise ValueError("run.tol: give run.dt or run.tol, not both (tol chooses the step)")
    run: dict = {
        "eps": _checks.positive_scalar("run.eps", given.get("eps", PAPER_VALUES["eps"])),
        "tf": _checks.positive_scalar("run.tf", given.get("tf", TF)),
    }
    if "tol" in given:
        run["dt"] = None
    else:
        run["dt"] = _checks.positive_scalar("run.dt", given.get("dt", DT))
    run["dtype"] = _checks.choice("run.dtype", given.get("dtype", Options.dtype), DTYPES)
    run["floquet"] = _checks.boolean("run.floquet", given.get("floquet", True))
    from .._margins import WINDOW

    run["near_miss_margin"] = _checks.number_in(
        "run.near_miss_margin", given.get("near_miss_margin", Options.near_miss_margin), 0.0, WINDOW
    )
    if "tol" in given:
        run["tol"] = _checks.tolerance("run.tol", given["tol"])
    if "peak_control_bound" in given:
        run["peak_control_bound"] = _checks.positive_scalar(
            "run.peak_control_bound", given["peak_control_bound"]
        )
    if "chunk_size" in given:
        run["chunk_size"] = _checks.integer("run.chunk_size", given["chunk_size"])
    out = raw.get("output", {}).get("path", "out/sweep.nc")
    output_path(out, "output.path")
    return {"grid": grid, "initial_conditions": ic, "run": run, "output": {"path": out}}


def output_path(path, name: str) -> str:
    if not isinstance(path, str) or not path.endswith((".nc", ".zarr")):
        raise ValueError(f"{name}: must be a path ending in .nc or .zarr, got {path!r}")
    return path


def initial_conditions(ic: dict) -> np.ndarray:
    if ic["kind"] == "file":
        return load_ics(ic["path"], "initial_conditions.path")
    return sample_ics(ic["count"], ic["radius"], ic["seed"], ic["kind"])


def sweep_shape(cfg: dict, x0: np.ndarray) -> tuple:
    """(len k_u, len k_v, len M, len T, number of initial conditions)."""
    return tuple(len(cfg["grid"][k]) for k in GRID_KEYS) + (len(x0),)


def config_hash(cfg: collections.abc.Mapping, x0: np.ndarray, n_p: int | None) -> str:
    """What the stored numbers depend on, hashed: the grid, the initial conditions themselves (not the
    file they came from), the run settings (eps, tf, dt or tol, dtype, near_miss_margin) and the
    engine's shared steps per period (None with tol). The chunk size, the output path,
    peak_control_bound and floquet are left out: they change no stored number."""
    r = cfg["run"]
    run = {k: r[k] for k in ("eps", "tf", "dt", "dtype")}
    run.update(tol=r.get("tol"), near_miss_margin=r["near_miss_margin"])
    doc = json.dumps(
        {
            "grid": cfg["grid"],
            "run": run,
            "steps_per_period": None if n_p is None else int(n_p),
            "method": "rk4",
            "x0_sha256": hashlib.sha256(np.ascontiguousarray(x0, "<f8").tobytes()).hexdigest(),
        },
        sort_keys=True,
    )
    return hashlib.sha256(doc.encode()).hexdigest()
