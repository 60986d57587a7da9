#!/usr/bin/env bash
# The explorer as a page: Study 5 (notebooks/05_explore.py, or the jupytext notebook named by
# $RSJAX_VOILA_NOTEBOOK) converted to build/voila/NAME.ipynb and served by Voila. The browser check
# (tests/explore/test_explore_browser.py) runs this very command, with its own port. Arguments go
# to voila (--port=8866 ...).
# The page has no console errors: jupytext's JupyterLab extension, installed with jupytext, fails to
# load in Voila's page, so it is left out; and the template (scripts/jupyter/voila/templates/rsjax)
# is Voila's lab template without the Font Awesome stylesheets it fetches from a CDN (no widget here
# uses them, and offline they fail to load).
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
src=${RSJAX_VOILA_NOTEBOOK:-$root/notebooks/05_explore.py}
out=${RSJAX_VOILA_DIR:-$root/build/voila}
mkdir -p "$out"
ipynb="$out/$(basename "${src%.*}").ipynb"
python -m jupytext --quiet --to notebook --output "$ipynb" "$src"
export JUPYTER_PATH="$root/scripts/jupyter${JUPYTER_PATH:+:$JUPYTER_PATH}"
cd "$out"
exec python -m voila "$ipynb" --template=rsjax \
  --VoilaConfiguration.extension_denylist=jupyterlab-jupytext "$@"
