import os
import shutil
import tempfile

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")  # figures are files here, never windows

# One persistent compilation cache for the whole test run, shared by this process, the CLI
# subprocesses, the Dask workers and the notebook kernels (they inherit RSJAX_CACHE_DIR, which every
# rsjax entry point reads in enable_compilation_cache): each engine shape compiles once per run,
# not once per process. A fresh folder per run, so that the tests neither read nor fill the user's
# cache and every run starts cold, as CI does. RSJAX_TEST_CACHE_DIR names the folder instead (kept
# afterwards, for a warm rerun); pytest-xdist workers inherit it from the controlling process.
_OWN_CACHE = not os.environ.get("RSJAX_TEST_CACHE_DIR")
if _OWN_CACHE:
    os.environ["RSJAX_TEST_CACHE_DIR"] = tempfile.mkdtemp(prefix="rsjax-test-jax-cache-")
CACHE_DIR = os.environ["RSJAX_TEST_CACHE_DIR"]
os.environ["RSJAX_CACHE_DIR"] = CACHE_DIR

import rsjax  # noqa: E402  (float64 on, as at every package entry point)

# Two CPU devices, as the CLI uses, so the sharded path is what the tests exercise.
rsjax.use_all_cores(2)
rsjax.enable_compilation_cache(CACHE_DIR)


def pytest_addoption(parser):
    parser.addoption("--runslow", action="store_true", default=False, help="run the slow checks")
    # the real-browser test of the explorer (tests/explore/test_explore_browser.py, marked "browser"):
    # outside the suite, run by scripts/browser_check.sh (Voila and headless Chromium; skipped without
    # --browser)
    parser.addoption("--browser", action="store_true", default=False, help="run the browser test")


def runslow(config) -> bool:
    return bool(config.getoption("--runslow") or os.environ.get("RSJAX_RUNSLOW"))


# Under pytest-xdist (addopts: --dist loadgroup) each test module runs on one worker, where its
# module fixtures are made once, except the notebooks, one kernel each, which spread over the
# workers. The work is handed out in collection order: the longest modules first, so that the
# workers finish at about the same time, and the notebooks last, whose kernels then find most of
# the engines they compile (the same shapes as the tests') in the shared compilation cache. How
# long a module takes is what the last run measured (pytest's cache, "rsjax/module_seconds"), or
# on a fresh clone the size of its file: no order is kept by hand.
SPREAD = {"test_notebooks"}
SECONDS_KEY = "rsjax/module_seconds"
# Modules that run the same programs (the same shapes and options, chosen so on purpose) share one
# group, so one worker runs them one after the other and the second finds the first's programs
# compiled in its process: module -> the module whose group it joins. test_tune's training set and
# grid are tuned again by test_tune's compile-once test, test_summary and test_cli (tune --json); test_cli's
# grad of a NaN metric is test_gradient's batch form (3 ICs, 60 s, forward).
SHARED = {name: "test_tune" for name in ("test_summary", "test_cli", "test_gradient")}


def _group(module: str) -> str:
    return SHARED.get(module, module)


def _module_weights(config, items) -> dict:
    cache = getattr(config, "cache", None)
    seconds = (cache.get(SECONDS_KEY, {}) if cache is not None else {}) or {}
    paths = {item.module.__name__: item.path for item in items}
    if set(paths) <= set(seconds):
        return {name: seconds[name] for name in paths}
    return {name: float(os.path.getsize(path)) for name, path in paths.items()}


def pytest_collection_modifyitems(config, items):
    weight = _module_weights(config, items)
    group_weight: dict = {}
    for name, w in weight.items():
        group_weight[_group(name)] = group_weight.get(_group(name), 0.0) + w

    def order(item):  # a group's modules together, the heaviest group first (stable within a module)
        name = item.module.__name__
        return (name in SPREAD, -group_weight[_group(name)], _group(name), -weight[name], name)

    items.sort(key=order)
    for item in items:
        if item.module.__name__ not in SPREAD:
            item.add_marker(pytest.mark.xdist_group(_group(item.module.__name__)))
    if not config.getoption("--browser"):  # the browser test only on request (see pytest_addoption)
        off = pytest.mark.skip(reason="browser: run with --browser (scripts/browser_check.sh)")
        for item in items:
            if item.get_closest_marker("browser"):
                item.add_marker(off)
    if runslow(config):
        return
    skip = pytest.mark.skip(reason="slow: run with --runslow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


def pytest_xdist_auto_num_workers(config):
    """-n auto: one worker per core this process may use, at most 4 (each holds its own compiled
    engines; the suite has no more than a few long modules to spread)."""
    from rsjax._runtime import usable_cores

    return max(1, min(usable_cores(), 4))


_MODULE_SECONDS: dict = {}


def pytest_runtest_logreport(report):
    """Each module's time (setup, call, teardown), summed on the controlling process, which also
    receives the workers' reports, for the next run's order."""
    module = os.path.splitext(os.path.basename(report.location[0]))[0]
    _MODULE_SECONDS[module] = _MODULE_SECONDS.get(module, 0.0) + float(report.duration)


def pytest_sessionfinish(session):
    cache = getattr(session.config, "cache", None)
    if cache is not None and not hasattr(session.config, "workerinput") and _MODULE_SECONDS:
        cache.set(SECONDS_KEY, {**(cache.get(SECONDS_KEY, {}) or {}), **_MODULE_SECONDS})


def pytest_unconfigure(config):
    # the process that made the folder removes it (not an xdist worker, not a folder given to us)
    if _OWN_CACHE and not hasattr(config, "workerinput"):
        shutil.rmtree(CACHE_DIR, ignore_errors=True)


@pytest.fixture(scope="session")
def slow_checks(request) -> bool:
    """Whether this run also does the slow checks (--runslow): then stored oracle values are
    recomputed by their independent solvers and compared with what tests/data holds."""
    return runslow(request.config)


@pytest.fixture(scope="session")
def jax_cache_dir() -> str:
    """The run's persistent compilation cache (also $RSJAX_CACHE_DIR of every subprocess)."""
    return CACHE_DIR


@pytest.fixture(scope="session")
def oracle(slow_checks):
    """oracle(name, *args): a stored value of an independent reference solve (tests/helpers/oracles.py,
    tests/data/oracles.json); recomputed and compared with the stored one under --runslow."""
    from helpers import oracles

    return oracles.Store(recompute=slow_checks)


@pytest.fixture(scope="session")
def paper_solution():
    """The canonical run: Section IV's initial condition at the paper's values (18), the default
    step and horizon (600 s), for every test that checks the paper's case against the API."""
    return rsjax.simulate(rsjax.PAPER_X0)


@pytest.fixture
def ram(monkeypatch):
    """ram(nbytes, available=None): this machine's memory as the checks see it (physical, and
    available now: the same unless given), for the refusals that depend on it."""
    from rsjax import _checks

    def set_ram(nbytes, available=None):
        monkeypatch.setattr(_checks, "physical_memory", lambda: nbytes)
        monkeypatch.setattr(_checks, "available_memory", lambda: nbytes if available is None else available)

    return set_ram
