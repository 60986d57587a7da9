"""The explorer in a real browser: Voila serves the notebook (scripts/voila.sh, the documented
command), headless Chromium renders it, Selenium moves a slider and reads the numbers the page
shows back; the heatmap must keep its place and the console hold no SEVERE entry. And the docs
site, built, served and opened: the Performance and Architecture pages' inline SVG figures must
have every shape drawn on screen.

Outside the suite: marked ``browser`` and skipped unless pytest is given ``--browser``
(tests/conftest.py); ``scripts/browser_check.sh`` installs what it needs and runs it. It needs
Debian's Chromium and its driver (/usr/bin/chromium, /usr/bin/chromedriver) and the ``browser``
and ``docs`` extras (voila, selenium, mkdocs); without them it skips with one message.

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
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import time

import pytest
from helpers import load_module

import rsjax

ROOT = pathlib.Path(__file__).resolve().parents[2]
# the explorer's notebook (jupytext percent format); RSJAX_BROWSER_NOTEBOOK names another one
NOTEBOOK = pathlib.Path(os.environ.get("RSJAX_BROWSER_NOTEBOOK") or ROOT / "notebooks" / "05_explore.py")
# the screenshot for the docs shows the notebook as a user sees it: its full mode (256 initial
# conditions and the heatmap), not the quick one the check runs by default
SCREENSHOT = os.environ.get("RSJAX_BROWSER_SCREENSHOT")
FULL = bool(SCREENSHOT)
VOILA = ROOT / "scripts" / "voila.sh"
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
    work = tmp_path_factory.mktemp("voila")
    port = _free_port()
    env = dict(os.environ, PYDEVD_DISABLE_FILE_VALIDATION="1")
    if not FULL:  # the notebook's quick mode (64 initial conditions, a 3 x 3 heatmap)
        env["RSJAX_NOTEBOOK_QUICK"] = "1"
    env.pop("MPLBACKEND", None)  # the kernel's own (inline) backend, as in a user's notebook
    env.pop("RSJAX_NOTEBOOK_STATIC", None)  # a live page
    env.update(RSJAX_VOILA_NOTEBOOK=str(NOTEBOOK), RSJAX_VOILA_DIR=str(work))
    log = open(work / "voila.log", "w")  # closed below
    # the documented command (docs/explore.md), on a free port of this machine
    cmd = ["bash", str(VOILA), f"--port={port}", "--no-browser", "--Voila.ip=127.0.0.1"]
    cmd += ["--show_tracebacks=True"]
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


def _severe(driver) -> list[str]:
    """The SEVERE entries of the browser's console since the last call (reading drains the log)."""
    return [e.get("message", "") for e in driver.get_log("browser") if e.get("level") == "SEVERE"]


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
    t_first = time.monotonic() - t0
    gen0 = _quiet(driver, REDRAW_TIMEOUT, "the page to be quiet (status ready, unchanged)")
    before, median0 = _settings(driver), _value(driver, "median")
    t_load = time.monotonic() - t0
    # the explorer is the page's first output, and a live page holds nothing only a static one needs
    # (the snapshot's image, the scripted sweep's table): those run where widgets cannot
    page = driver.execute_script(
        """const outs = Array.from(document.querySelectorAll('.jp-OutputArea-output'));
        const first = outs.find(o => o.textContent.trim() || o.querySelector('img, .rsjax-explorer'));
        const foreign = sel => Array.from(document.querySelectorAll(sel)).filter(
            e => !e.closest('.rsjax-explorer') && e.closest('.jp-OutputArea-output')).length;
        return {first_is_explorer: !!(first && first.querySelector('.rsjax-explorer')),
                images: foreign('img'), tables: foreign('table')};"""
    )
    assert page == {"first_is_explorer": True, "images": 0, "tables": 0}, page
    heat = lambda: driver.find_element("css selector", ".rsjax-heatmap")
    assert heat().is_displayed() and heat().size["width"] > 100, "no heatmap beside the sliders"
    heat_at = heat().location

    # ten options to the right: the gain slider's values are about 4.7% apart, so k_u grows by
    # about a half
    _step_slider(driver, "k_u", 10, before)
    moved = lambda st: st["k_u"] > before["k_u"] * 1.3
    gen1 = _ready_after(driver, gen0, REDRAW_TIMEOUT, "the redraw after the k_u move", moved)
    after, median1 = _settings(driver), _value(driver, "median")
    t_move = time.monotonic() - t0 - t_load

    print(f"generation {gen0} -> {gen1}: k_u {before['k_u']!r} -> {after['k_u']!r}")
    print(
        f"median {median0!r} -> {median1!r}; first answer in {t_first:.1f} s, page quiet (heatmap "
        f"drawn) in {t_load:.1f} s, moved in {t_move:.1f} s"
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
    # the heatmap keeps its place while the numbers beside it change (a click maps through it)
    assert heat().location == heat_at, (heat_at, heat().location)
    assert not _severe(driver), "SEVERE entries in the browser console"
    assert after["k_u"] > before["k_u"] * 1.3, (before, after)
    assert {k: v for k, v in after.items() if k != "k_u"} == {k: v for k, v in before.items() if k != "k_u"}
    assert median1 != median0, (median0, median1)
    assert median1 == pytest.approx(_api_median(after), rel=1e-9, nan_ok=True), after
    # leaving the page: Voila's widget manager sends a shutdown beacon for the kernel on unload,
    # which this Voila answers 403 (the page sets no _xsrf cookie for it to send): a Voila matter,
    # named here narrowly so that any other entry still fails (and the next pages start clean)
    driver.get("about:blank")
    left = [m for m in _severe(driver) if not re.search(r"/voila/api/shutdown/\S+ .*\(Forbidden\)", m)]
    assert not left, left


# ---- the docs site's inline figures ------------------------------------------------------------


@pytest.fixture(scope="module")
def docs_url(tools, tmp_path_factory):
    """The docs site built (``mkdocs build --strict``, the studies not executed: they have their own
    test) and served over HTTP on a free port."""
    pytest.importorskip("mkdocs")
    site = tmp_path_factory.mktemp("docs") / "site"
    env = dict(os.environ, RSJAX_DOCS_NOTEBOOKS="skip", NO_MKDOCS_2_WARNING="1")
    res = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(site)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
    )
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    port = _free_port()
    cmd = [sys.executable, "-m", "http.server", str(port), "--bind", "127.0.0.1", "--directory", str(site)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 30
        while True:
            with contextlib.suppress(OSError):
                with socket.create_connection(("127.0.0.1", port), timeout=1):
                    break
            if time.monotonic() > deadline:
                pytest.fail(f"http.server did not listen on {port}")
            time.sleep(0.2)
        yield f"http://127.0.0.1:{port}/"
    finally:
        proc.terminate()
        proc.wait(timeout=10)


# what the page's figure is drawn from: docs/hooks.py makes each inline SVG at build time
FIGURES = {"performance": "bench", "architecture": "architecture"}

SHAPES_JS = """
const svg = document.querySelector('article .rsjax-figure svg');
if (!svg) return null;
svg.scrollIntoView({block: 'center'});
const box = svg.getBoundingClientRect();
const paths = Array.from(svg.querySelectorAll('path'));
// what is drawn: paths and glyph uses outside <defs> and <clipPath> (those only define), less the
// empty ones (a space's glyph has no outline)
const target = e => e.tagName === 'use' ? svg.querySelector(e.getAttribute('xlink:href')) : e;
const empty = e => { const t = target(e); return !t || !(t.getAttribute('d') || '').trim(); };
const shapes = Array.from(svg.querySelectorAll('path, use'))
  .filter(e => !e.closest('defs, clipPath') && !empty(e));
const onScreen = shapes.filter(p => {
  const r = p.getBoundingClientRect();
  return (r.width > 0 || r.height > 0) && r.right > box.left && r.left < box.right
    && r.bottom > box.top && r.top < box.bottom;
});
return {width: box.width, height: box.height, paths: paths.length, shapes: shapes.length,
        on_screen: onScreen.length,
        inside_p: !!svg.closest('p'), breaks: svg.querySelectorAll('br, p').length};
"""


@pytest.mark.parametrize("page", sorted(FIGURES))
def test_docs_figure_is_drawn_on_screen(docs_url, browser, page):
    """The Performance and Architecture pages' figures: inline SVG, once blank because Markdown broke
    them with <p> and <br />. In the browser, the SVG holds every shape the build drew, sized and
    on screen, and the console has no SEVERE entry."""
    hooks = load_module("_rsjax_docs_hooks", ROOT / "docs" / "hooks.py")
    if FIGURES[page] == "architecture":
        svg = hooks.architecture_figure()
    else:
        svg = hooks.bench_figure(hooks._bench())
    drawn = svg.count("<path")
    browser.get(docs_url + page + "/")
    got = _wait(browser, 30, f"the {page} figure", lambda d: d.execute_script(SHAPES_JS))
    print(f"{page}: {got}")
    assert got["width"] > 300 and got["height"] > 150, got
    assert not got["inside_p"] and got["breaks"] == 0, got
    assert got["paths"] == drawn, (got, drawn)  # the browser did not end the SVG early
    # every drawn shape (boxes, arrows, dots, lines, each glyph of the labels) has its size, in view
    assert got["shapes"] >= 50 and got["on_screen"] == got["shapes"], got
    assert not _severe(browser), "SEVERE entries in the browser console"
