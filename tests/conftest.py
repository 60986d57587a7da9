import os

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")   # figures are files here, never windows

import rsjax  # noqa: F401  (float64 on, as at every package entry point)

# Two CPU devices, as the CLI uses, so the sharded path is what the tests exercise.
rsjax.use_all_cores(2)


def pytest_addoption(parser):
    parser.addoption("--runslow", action="store_true", default=False, help="run the slow checks")


def pytest_collection_modifyitems(config, items):
    if config.getoption("--runslow") or os.environ.get("RSJAX_RUNSLOW"):
        return
    skip = pytest.mark.skip(reason="slow: run with --runslow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)
