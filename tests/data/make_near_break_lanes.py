"""Make tests/data/near_break_lanes.json: lanes that enter the ball within 0.025 s of a half-period
breakpoint kT/2, where the tol certificate's two runs can share an error (tests/engine/
test_certify.py), and their dense references.

    .venv/bin/python tests/data/make_near_break_lanes.py      # under a minute

The lanes: the initial conditions IDX of rsjax.sample_ics(4096, 1.0, 0, "sphere") (the bench's
standard case) at the paper's point. They were the eight worst of the 32 whose unflagged hitting
times at tol 1e-6 with Options(tol_kappa=3e-2) (a value now refused) were more than tol off rsjax's
own at dt 0.001; each enters 0.003 to 0.021 s from a multiple of T/2. The engine only chose them;
the reference of each is make_near_miss_lanes.reference (SciPy's LSODA at rtol 1e-11, half period
by half period, max_step 0.001 s near eps, every dip found on the dense output), independent of it.
"""

from __future__ import annotations

import json
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

from make_near_miss_lanes import reference  # noqa: E402

import rsjax  # noqa: E402

OUT = pathlib.Path(__file__).resolve().parent / "near_break_lanes.json"
N, SEED = 4096, 0
IDX = (3816, 4058, 2635, 3689, 1085, 1521, 1218, 785)
TF = 300.0


def main():
    x0 = rsjax.sample_ics(N, 1.0, SEED, "sphere")[list(IDX)]
    lanes = []
    for i, x in zip(IDX, x0):
        ref = reference(x, tf=TF)
        lanes.append(dict(ic=i, x0=[float(v) for v in x], t_hit=ref["t_hit"]))
        print(i, ref["t_hit"], flush=True)
    OUT.write_text(json.dumps(dict(n=N, seed=SEED, tf=TF, lanes=lanes), indent=1) + "\n")


if __name__ == "__main__":
    main()
