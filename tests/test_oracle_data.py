"""The stored oracle values (tests/data/oracles.json, made by tests/data/regenerate.py): complete,
and, under --runslow, what the independent solvers in tests/helpers/oracles.py give today."""

import math

import pytest
from helpers import oracles


def _arg(text: str):
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def test_every_fixed_value_is_stored(oracle):
    stored = set(oracle.data)
    missing = [oracles.key(n, *a) for n, a in oracles.all_keys() if oracles.key(n, *a) not in stored]
    assert not missing, f"run tests/data/regenerate.py: {missing} not stored"
    lanes = [k for k in stored if k.startswith("dips_lane/")]
    assert lanes and any(k.endswith("/inf") for k in lanes)
    for k in stored:  # every key names an oracle and its arguments
        name, *args = k.split("/")
        assert name in oracles._FUNCS and oracles.key(name, *map(_arg, args)) == k, k
    assert not any(isinstance(v, float) and math.isnan(v) for v in oracle.data.values())


@pytest.mark.slow
def test_every_stored_value_is_what_its_solver_gives(oracle):
    """Recompute every stored value (those a test read were recomputed and compared there already;
    this covers the rest, e.g. a test_dips lane its search no longer picks)."""
    assert oracle.recompute
    for k in sorted(oracle.data):
        name, *args = k.split("/")
        oracle(name, *map(_arg, args))
