"""Recompute the oracle values in tests/data/oracles.json (see tests/helpers/oracles.py) and rewrite it.

    PYTHONPATH=. python tests/data/regenerate.py            # all of them (a few minutes)
    PYTHONPATH=. python tests/data/regenerate.py dips_lane  # only the keys starting with these

The tests compare against the stored values; `pytest --runslow` recomputes every value a test reads
and fails where it no longer agrees with the file, so a change to the equations or to a reference
solver's settings cannot leave the file stale unnoticed. Which lanes of test_dips are stored is
chosen by test_dips' own search (the engine singles out the shallow entries); a lane the search
asks for that is not stored is computed during the test, with a warning to rerun this script.
"""

import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))  # tests/

import rsjax  # noqa: E402

rsjax.use_all_cores(2)  # as the tests run the engine (the lanes' selection)

from helpers import oracles  # noqa: E402

if __name__ == "__main__":
    oracles.regenerate(sys.argv[1:])
