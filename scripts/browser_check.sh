#!/usr/bin/env bash
# The explorer in a real browser, and the docs site's figures (tests/explore/test_explore_browser.py, outside the suite and
# its time budget): installs what is missing (Debian's Chromium and its driver with apt, the
# "browser" and "docs" extras with pip into .venv), then runs the test. Without apt (or when it fails) it says so in one line and exits 0.
# Arguments go to pytest. RSJAX_BROWSER_SCREENSHOT=docs/images/explore.png also saves the page.
set -euo pipefail
cd "$(dirname "$0")/.."
skip() {
  echo "browser test skipped: Chromium could not be installed ($1)"
  exit 0
}
if [[ ! -x /usr/bin/chromium || ! -x /usr/bin/chromedriver ]]; then
  command -v apt-get >/dev/null || skip "no apt-get"
  sudo=()
  if [[ $(id -u) != 0 ]]; then
    sudo -n true 2>/dev/null || skip "not root, and no password-less sudo"
    sudo=(sudo -n)
  fi
  log=$(mktemp)
  # no recommends: the browser and its driver, nothing else (about 370 MB)
  if ! { "${sudo[@]}" apt-get update -qq &&
    DEBIAN_FRONTEND=noninteractive "${sudo[@]}" apt-get install -y -qq --no-install-recommends \
      chromium chromium-driver; } >"$log" 2>&1; then
    skip "apt-get failed: $(grep -E '^(E|W):' "$log" | tail -1 || tail -1 "$log")"
  fi
  rm -f "$log"
fi
if [[ ! -x .venv/bin/python ]]; then
  python3 -m venv .venv
fi
. .venv/bin/activate
# the explorer's page (voila, selenium) and the docs site whose figures it checks (mkdocs)
if ! python -c "import voila, selenium, jupytext, ipywidgets, mkdocs, material, mkdocstrings" 2>/dev/null; then
  log=$(mktemp)
  python -m pip install -q -e ".[browser,docs]" >"$log" 2>&1 || {
    tail -20 "$log"
    exit 1
  }
  rm -f "$log"
fi
exec python -m pytest -n0 tests/explore/test_explore_browser.py --browser -q "$@"
