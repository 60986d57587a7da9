"""Each default in one home (rsjax._options): no numeric default of tf, dt or stiff_limit is written
in more than one signature of the package, and the CLI's defaults are the API's."""

from __future__ import annotations

import ast
import collections
import inspect
import pathlib

import pytest

import rsjax
from rsjax import _options
from rsjax.cli import build_parser

PACKAGE = pathlib.Path(rsjax.__file__).parent
# a step, a horizon or a stiffness cap, under each spelling a signature uses
NAMES = {"tf", "dt", "stiff_limit", "verify_tf", "verify_dt", "horizon"}


def _numeric_defaults() -> dict:
    """{(parameter, value): [function sites]} for every number written as a default of NAMES."""
    out = collections.defaultdict(list)
    for path in sorted(PACKAGE.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            a = node.args
            pos = a.posonlyargs + a.args
            pairs = list(zip(pos[len(pos) - len(a.defaults) :], a.defaults))
            pairs += [(k, d) for k, d in zip(a.kwonlyargs, a.kw_defaults) if d is not None]
            for arg, d in pairs:
                if arg.arg in NAMES and isinstance(d, ast.Constant) and type(d.value) in (int, float):
                    out[arg.arg].append(f"{path.relative_to(PACKAGE)}:{node.lineno} {node.name}={d.value}")
    return out


def test_no_numeric_default_of_tf_dt_or_stiff_limit_is_written_twice():
    twice = {name: sites for name, sites in _numeric_defaults().items() if len(sites) > 1}
    assert not twice, f"write these as the rsjax._options constants instead: {twice}"


def test_the_walk_sees_a_numeric_default(tmp_path, monkeypatch):
    # the check above can fail: a module with two literal defaults is found
    (tmp_path / "m.py").write_text("def a(tf=600.0):\n    pass\n\n\ndef b(*, tf=600.0):\n    pass\n")
    monkeypatch.setattr(__import__(__name__), "PACKAGE", tmp_path)
    assert len(_numeric_defaults()["tf"]) == 2


def test_the_entries_read_the_one_home():
    for f in (rsjax.simulate, rsjax.settle, rsjax.settle_surface, rsjax.landscape, rsjax.gradient):
        assert inspect.signature(f).parameters["tf"].default == _options.TF, f.__name__
    sig = inspect.signature(rsjax.tune).parameters
    assert (sig["verify_tf"].default, sig["verify_dt"].default) == (_options.TF, _options.DT)
    assert (sig["dt"].default, sig["horizon"].default) == (_options.TUNE_DT, _options.TUNE_HORIZON)
    assert sig["stiff_limit"].default == _options.TUNE_STIFF_LIMIT
    assert inspect.signature(rsjax.metric).parameters["stiff_limit"].default == _options.METRIC_STIFF_LIMIT
    run = rsjax.SweepConfig.from_dict({})["run"]
    assert (run["tf"], run["dt"]) == (_options.TF, _options.DT)
    parser = build_parser()
    grad = ["grad", "--metric", "max_hitting_time"]
    for argv in (["simulate"], ["settle"], grad, ["tune"]):
        assert parser.parse_args(argv).tf == _options.TF, argv
    assert parser.parse_args(grad).dt == _options.DT
    tune = parser.parse_args(["tune"])
    assert (tune.dt, tune.horizon) == (_options.TUNE_DT, _options.TUNE_HORIZON)


def test_tol_kappa_above_the_tested_default_is_refused_naming_it():
    # looser answers let the certificate pass hitting times off by more than tol (tol 1e-6,
    # tol_kappa 3e-2: 3.6 tol on entries within 0.02 s of a half period), so they are refused
    assert rsjax.Options(tol_kappa=1e-3).tol_kappa == 1e-3
    assert rsjax.Options().tol_kappa == 3e-3
    with pytest.raises(ValueError, match=r"^tol_kappa: must be a number in \(0, 0\.003\], got 0\.03$"):
        rsjax.Options(tol_kappa=3e-2)
