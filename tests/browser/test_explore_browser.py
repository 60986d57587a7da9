"""The explorer in a real browser: Voila serves the notebook, headless Chromium renders it, Selenium
moves a slider and reads the numbers the page shows back.

Outside the suite: marked ``browser`` and skipped unless pytest is given ``--browser``
(tests/conftest.py); ``scripts/browser_check.sh`` installs what it needs and runs it. It needs
Debian's Chromium and its driver (/usr/bin/chromium, /usr/bin/chromedriver) and the ``browser``
extra (voila, selenium); without them it skips with one message.

The page is read through the explorer's DOM contract: the root has the CSS class
``rsjax-explorer``; each slider the class ``rsjax-<name>``; the status ``.rsjax-state`` has
``data-state`` ("busy" / "ready") and ``data-generation`` (one more per finished redraw); each
number is a ``.rsjax-value`` with ``data-name`` and ``data-value`` (the float's repr), and
``.rsjax-settings`` holds the settings as JSON in ``data-json``.

The screenshot goes to the test's temporary folder (the path is printed); with
RSJAX_BROWSER_SCREENSHOT set (a path, relative to the repository root), it is copied there too.
"""

from __future__ import annotations

import contextlib
import importlib
import importlib.util
import json
import math
import os
import pathlib
import shutil
import socket
import subprocess
import sys
import tempfile
import time

import pytest

import rsjax

ROOT = pathlib.Path(__file__).resolve().parents[2]
# the explorer's notebook (jupytext percent format); RSJAX_BROWSER_NOTEBOOK names another one
NOTEBOOK = pathlib.Path(os.environ.get("RSJAX_BROWSER_NOTEBOOK") or ROOT / "notebooks" / "05_explore.py")
# the screenshot for the docs shows the notebook as a user sees it: its full mode (256 initial
# conditions and the heatmap), not the quick one the check runs by default
SCREENSHOT = os.environ.get("RSJAX_BROWSER_SCREENSHOT")
FULL = bool(SCREENSHOT)
CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"
# the first page load executes the notebook (import rsjax, compile and run the first settle); a
# redraw with a changed gain recompiles nothing the first did not
LOAD_TIMEOUT = 300
REDRAW_TIMEOUT = 180

pytestmark = pytest.mark.browser


def _missing() -> list[str]:
    out = [p for p in (CHROMIUM, CHROMEDRIVER) if not os.access(p, os.X_OK)]
    out += [m for m in ("voila", "selenium", "jupytext") if importlib.util.find_spec(m) is None]
    return out


@pytest.fixture(scope="module")
def tools():
    missing = _missing()
    if missing:
        pytest.skip(
            "browser test: missing " + ", ".join(missing) + " (scripts/browser_check.sh installs them)"
        )


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def voila_url(tools, tmp_path_factory):
    """Voila serving the notebook (converted to .ipynb in a temporary folder) on a free port."""
    import jupytext

    work = tmp_path_factory.mktemp("voila")
    ipynb = work / (NOTEBOOK.stem + ".ipynb")
    jupytext.write(jupytext.read(NOTEBOOK), ipynb)
    port = _free_port()
    env = dict(os.environ, PYDEVD_DISABLE_FILE_VALIDATION="1")
    if not FULL:  # the notebook's quick mode (64 initial conditions, no heatmap)
        env["RSJAX_NOTEBOOK_QUICK"] = "1"
    env.pop("MPLBACKEND", None)  # the kernel's own (inline) backend, as in a user's notebook
    log = open(work / "voila.log", "w")  # closed below
    cmd = [sys.executable, "-m", "voila", str(ipynb), f"--port={port}", "--no-browser"]
    # jupytext's JupyterLab extension (installed with jupytext) fails to load in Voila's page
    cmd += ["--Voila.ip=127.0.0.1", "--show_tracebacks=True"]
    cmd += ["--VoilaConfiguration.extension_denylist=jupyterlab-jupytext"]
    proc = subprocess.Popen(cmd, cwd=work, env=env, stdout=log, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}/"
    try:
        deadline = time.monotonic() + 60
        while True:
            if proc.poll() is not None:
                pytest.fail(f"voila exited ({proc.returncode}):\n{(work / 'voila.log').read_text()[-4000:]}")
            with contextlib.suppress(OSError):
                with socket.create_connection(("127.0.0.1", port), timeout=1):
                    break
            if time.monotonic() > deadline:
                pytest.fail(f"voila did not listen on {port} within 60 s")
            time.sleep(0.3)
        yield url
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        log.close()
        print(f"voila log: {work / 'voila.log'}")


@pytest.fixture(scope="module")
def browser(tools):
    webdriver = importlib.import_module("selenium.webdriver")
    profile = tempfile.mkdtemp(prefix="rsjax-chromium-")
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    # as root in a container: no sandbox; on a closed network: none of Chromium's own connections
    # (without these the machine refuses connections at every start)
    for flag in (
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-dev-shm-usage",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        f"--user-data-dir={profile}",
        "--window-size=1400,1800",
    ):
        opts.add_argument(flag)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(options=opts, service=webdriver.ChromeService(executable_path=CHROMEDRIVER))
    try:
        yield driver
    finally:
        with contextlib.suppress(Exception):
            for entry in driver.get_log("browser"):  # shown by pytest when the test fails
                if entry.get("level") == "SEVERE":
                    print("console:", entry.get("message"))
        driver.quit()
        shutil.rmtree(profile, ignore_errors=True)


def _wait(driver, timeout, what, fn):
    """fn(driver) until it returns something true (stale or absent elements count as not yet)."""
    exceptions = importlib.import_module("selenium.common.exceptions")
    wait = importlib.import_module("selenium.webdriver.support.wait")
    ignored = (exceptions.NoSuchElementException, exceptions.StaleElementReferenceException)
    try:
        return wait.WebDriverWait(driver, timeout, poll_frequency=0.25, ignored_exceptions=ignored).until(fn)
    except exceptions.TimeoutException:
        pytest.fail(f"timed out after {timeout} s waiting for {what}; page text:\n{_text(driver)[-3000:]}")


def _text(driver) -> str:
    with contextlib.suppress(Exception):
        return driver.find_element("tag name", "body").text
    return ""


def _state(driver) -> tuple[str, int]:
    el = driver.find_element("css selector", ".rsjax-status .rsjax-state")
    return el.get_attribute("data-state"), int(el.get_attribute("data-generation"))


def _ready_after(driver, generation: int, timeout: float, what: str, settled=lambda st: True) -> int:
    """Wait until the status is ready with a generation above ``generation`` and settings for which
    ``settled`` holds; return that generation."""

    def ready(d):
        state, gen = _state(d)
        return gen if state == "ready" and gen > generation and settled(_settings(d)) else None

    return _wait(driver, timeout, what, ready)


def _quiet(driver, timeout: float, what: str, still: float = 3.0) -> int:
    """Wait until the status is ready and has not changed for ``still`` seconds; return the
    generation. (The notebook's own cells move k_u and back after the first answer: the page is
    quiet once those redraws are done.)"""
    seen = {"state": None, "since": time.monotonic()}

    def quiet(d):
        now, state = time.monotonic(), _state(d)
        if state != seen["state"]:
            seen.update(state=state, since=now)
            return None
        return state[1] if state[0] == "ready" and now - seen["since"] >= still else None

    return _wait(driver, timeout, what, quiet)


def _value(driver, name: str) -> float:
    el = driver.find_element("css selector", f'.rsjax-numbers .rsjax-value[data-name="{name}"]')
    return float(el.get_attribute("data-value"))  # repr of a float, or "nan"


def _settings(driver) -> dict:
    return json.loads(driver.find_element("css selector", ".rsjax-settings").get_attribute("data-json"))


def _step_slider(driver, name: str, steps: int, before: dict) -> None:
    """Move the slider ``steps`` options to the right with the keyboard, as a user would: focus its
    handle (noUiSlider, in ipywidgets 8's SelectionSlider) and press the right arrow; each press
    is one move, and the explorer answers the last (a newer move supersedes a running one). Waits
    until the page's settings show a new value; pressed again if nothing changes for a while."""
    keys = importlib.import_module("selenium.webdriver.common.keys").Keys
    exceptions = importlib.import_module("selenium.common.exceptions")
    wait = importlib.import_module("selenium.webdriver.support.wait")
    ignored = (exceptions.NoSuchElementException, exceptions.StaleElementReferenceException)
    started = lambda d: _state(d)[0] == "busy" or _settings(d)[name] != before[name]
    for _ in range(3):
        handle = driver.find_element("css selector", f".rsjax-{name} .noUi-handle")
        handle.click()
        for _ in range(steps):
            handle.send_keys(keys.ARROW_RIGHT)
        try:
            wait.WebDriverWait(driver, 10, poll_frequency=0.1, ignored_exceptions=ignored).until(started)
            return
        except exceptions.TimeoutException:
            continue
    pytest.fail(f"pressing the right arrow on the {name} slider's handle changed nothing")


def _api_median(st: dict) -> float:
    p = rsjax.params(k_u=st["k_u"], k_v=st["k_v"], M=st["M"], T=st["T"])
    measure = {"measure": st["measure"]} if "measure" in st else {}  # the explorer's: "sphere"
    s = rsjax.settle(
        st["eps"],
        st["radius"],
        count=st["count"],
        seed=st["seed"],
        params=p,
        tf=st["tf"],
        dt=st["dt"],
        verify=False,
        **measure,
    )
    v = s.quantiles["0.5"]["value"]  # keyed by str(q)
    return math.nan if v is None else v


def test_slider_redraws_and_matches_api(voila_url, browser, tmp_path):
    driver, t0 = browser, time.monotonic()
    driver.get(voila_url)
    root = lambda d: d.find_element("css selector", ".rsjax-explorer")
    _wait(driver, LOAD_TIMEOUT, "the explorer to render", root)
    _ready_after(driver, 0, LOAD_TIMEOUT, "the first result (status ready)")
    gen0 = _quiet(driver, REDRAW_TIMEOUT, "the page to be quiet (status ready, unchanged)")
    before, median0 = _settings(driver), _value(driver, "median")
    t_load = time.monotonic() - t0

    # ten options to the right: the gain slider's values are about 4.7% apart, so k_u grows by
    # about a half
    _step_slider(driver, "k_u", 10, before)
    moved = lambda st: st["k_u"] > before["k_u"] * 1.3
    gen1 = _ready_after(driver, gen0, REDRAW_TIMEOUT, "the redraw after the k_u move", moved)
    after, median1 = _settings(driver), _value(driver, "median")
    t_move = time.monotonic() - t0 - t_load

    print(f"generation {gen0} -> {gen1}: k_u {before['k_u']!r} -> {after['k_u']!r}")
    print(
        f"median {median0!r} -> {median1!r}; page loaded and quiet in {t_load:.1f} s, moved in {t_move:.1f} s"
    )
    driver.execute_script("document.activeElement && document.activeElement.blur()")  # no caret
    shot = tmp_path / "explore.png"
    driver.find_element("css selector", ".rsjax-explorer").screenshot(str(shot))  # the app alone
    print(f"screenshot: {shot}")
    if SCREENSHOT:
        dest = ROOT / SCREENSHOT
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(shot, dest)
        print(f"screenshot copied to {dest}")

    assert gen1 > gen0
    assert after["k_u"] > before["k_u"] * 1.3, (before, after)
    assert {k: v for k, v in after.items() if k != "k_u"} == {k: v for k, v in before.items() if k != "k_u"}
    assert median1 != median0, (median0, median1)
    assert median1 == pytest.approx(_api_median(after), rel=1e-9, nan_ok=True), after
