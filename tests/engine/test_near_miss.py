"""Every hitting time is within tol of the exact solution, or it is flagged ``near_miss``.

The hard lanes are those whose first entry into the eps-ball is a shallow dip, or that had an
earlier approach that came close to eps without entering: there a small integration error moves the
hitting time by about T/2 (3 s at T = 6), and only the flag can keep the contract. A fixed
near-miss margin of 1e-4 misses such lanes at coarse steps, where the integration error in |x^|
exceeds it.

The lanes (tests/data/near_miss_lanes.json, made by tests/data/make_near_miss_lanes.py, see there):
of 512 seeded ICs on the unit sphere at the paper's point (eps 0.05, T 6), 16 whose first entry
is a dip less than 0.5% of eps deep, 16 with an earlier approach within 0.5% of eps, both spread
over their margins, and 8 drawn at random; each with a dense reference hitting time of SciPy's
LSODA (rtol 1e-11, atol 1e-13, max_step 0.01 s, 0.001 s near eps, half period by half period, dips
between its steps found on the dense output) of the tracking closed loop (1) + (13)-(14), and the
reference's entry depth and closest earlier approach. No LSODA runs here, except under --runslow,
which recomputes a few references and compares them with the stored ones.

What is checked (one simulate call per setting, on all the lanes at once):

- tol = 1e-3 and 1e-2: every lane not flagged has its hitting time within 2 tol of the reference,
  and its status agrees with the reference's (a lane the reference sees converge by 600 s is not
  reported not converged, or failed, unless flagged; nor the other way round).
- dt = 0.05 and 0.1: every unflagged lane within 0.02 s of the reference, statuses as above.
- Flags stay rare: on 256 fresh lanes (sample_ics(256, 1.0, 123, "sphere")) at tol = 1e-3 and at
  dt = 0.01 at most 1% of the lanes are flagged.
- The stored lanes are what they claim: the hard ones have reference margins below 0.5%, and the
  reference agrees with the fine engine run (dt 0.001) that picked them.
"""

from __future__ import annotations

import json

import helpers
import numpy as np
import pytest
from helpers.lanes import check_contract

import rsjax

DATA = helpers.DATA
LANES_FILE = DATA / "near_miss_lanes.json"
TF = 600.0
TOLS = (1e-3, 1e-2)  # simulate(tol=...): unflagged lanes within TOL_FACTOR * tol
TOL_FACTOR = 2.0
DTS = (0.05, 0.1, 0.2)  # simulate(dt=...): unflagged lanes within DT_ERR
DT_ERR = 0.02
RARE_N, RARE_SEED = 256, 123  # fresh lanes for the flag rate
RARE_TOL, RARE_DT = 1e-3, 0.01
RARE_MAX = 0.01  # at most 1% of them flagged
SHALLOW = 5e-3  # the hard lanes' margins (the generator's SHALLOW)
FINE_AGREE = 1e-4  # s: the fine run (dt 0.001) that picked the lanes against the reference
RECOMPUTE_AGREE = 1e-8  # s and eps units: a recomputed reference against the stored one
N_RECOMPUTE = 2  # references of each kind recomputed under --runslow


def _generator():
    return helpers.load_module("make_near_miss_lanes", DATA / "make_near_miss_lanes.py")


class Lanes:
    """The stored lanes as arrays: x0 (n, 5), the reference's t (NaN: not by 600 s), margins."""

    def __init__(self, data: dict):
        self.settings, self.params = data["settings"], data["params"]
        self.raw = data["lanes"]
        self.n = len(self.raw)
        self.ic = np.array([d["ic_index"] for d in self.raw])
        self.kind = [d["kind"] for d in self.raw]
        self.x0 = np.array([d["x0"] for d in self.raw], dtype=np.float64)
        r = [d["ref"] for d in self.raw]
        self.conv = np.array([d["converged"] for d in r])
        self.t = np.array([np.nan if d["t_hit"] is None else d["t_hit"] for d in r])
        self.entry = np.array([np.nan if d["entry_margin"] is None else d["entry_margin"] for d in r])
        # null: +inf, no earlier approach
        self.prior = np.array([np.inf if d["prior_margin"] is None else d["prior_margin"] for d in r])
        self.prior_t = [d["prior_t"] for d in r]


@pytest.fixture(scope="module")
def lanes():
    return Lanes(json.loads(LANES_FILE.read_text()))


@pytest.fixture(scope="module")
def runs(lanes):
    """simulate on all stored lanes, once per setting: ("tol", v) or ("dt", v)."""
    cache = {}

    def run(how, v):
        if (how, v) not in cache:
            cache[how, v] = rsjax.simulate(lanes.x0, tf=TF, **{how: v})
        return cache[how, v]

    return run


# ---- the stored lanes --------------------------------------------------------------------------------


def test_stored_lanes_are_hard_and_consistent(lanes):
    """The ICs are the generator's seeded ones; the hard lanes' reference margins are below 0.5%;
    the reference agrees with the fine run (dt 0.001) that picked the lanes; some lanes are hard
    ones of each kind, so nothing here passes vacuously."""
    s = lanes.settings
    x0 = rsjax.sample_ics(s["n_ics"], s["radius"], s["seed"], s["kind"])
    np.testing.assert_array_equal(lanes.x0, x0[lanes.ic])
    assert lanes.params == {k: float(v) for k, v in rsjax.params()._asdict().items()}
    assert s["shallow"] == SHALLOW and s["tf"] == TF
    kinds = {k: [j for j in range(lanes.n) if lanes.kind[j] == k] for k in ("entry", "prior", "random")}
    assert len(kinds["entry"]) >= 10 and len(kinds["prior"]) >= 10 and len(kinds["random"]) >= 4
    for j in kinds["entry"]:
        assert lanes.conv[j] and 0 < lanes.entry[j] < SHALLOW, (lanes.ic[j], lanes.entry[j])
    for j in kinds["prior"]:
        assert lanes.conv[j] and 0 < lanes.prior[j] < SHALLOW, (lanes.ic[j], lanes.prior[j])
    for j, d in enumerate(lanes.raw):
        fine = d["fine"]
        assert (fine["status"] == "converged") == bool(lanes.conv[j]), (lanes.ic[j], fine)
        if lanes.conv[j]:
            assert abs(fine["t_hit"] - lanes.t[j]) < FINE_AGREE, (lanes.ic[j], fine["t_hit"], lanes.t[j])


@pytest.mark.slow
def test_stored_references_recompute(lanes):
    """--runslow: the dense LSODA reference of the N_RECOMPUTE earliest-hitting lanes of each kind,
    recomputed, equals the stored one."""
    gen = _generator()
    for kind in ("entry", "prior", "random"):
        js = sorted(
            (j for j in range(lanes.n) if lanes.kind[j] == kind and lanes.conv[j]), key=lambda j: lanes.t[j]
        )[:N_RECOMPUTE]
        for j in js:
            got, want = gen.plain(gen.reference(lanes.x0[j], lanes.params, TF)), lanes.raw[j]["ref"]
            where = f"ic {lanes.ic[j]} ({kind})"
            assert got["converged"] == want["converged"], where
            for k in ("t_hit", "t_exit", "entry_margin", "prior_margin", "prior_t"):
                g, w = got[k], want[k]
                if w is None:
                    assert g is None, (where, k, g, w)
                else:
                    assert abs(g - w) <= RECOMPUTE_AGREE, (where, k, g, w)


# ---- the contract --------------------------------------------------------------------------------


@pytest.mark.parametrize("tol", TOLS)
def test_contract_at_tol(lanes, runs, tol):
    """simulate(tol=tol): every unflagged lane within 2 tol of the reference, statuses agreeing."""
    check_contract(runs("tol", tol), lanes, TOL_FACTOR * tol, f"tol={tol:g}")


@pytest.mark.parametrize("dt", DTS)
def test_contract_at_dt(lanes, runs, dt):
    """simulate(dt=dt): every unflagged lane within 0.02 s of the reference, statuses agreeing."""
    check_contract(runs("dt", dt), lanes, DT_ERR, f"dt={dt:g}")


# ---- flags stay rare -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def fresh():
    return rsjax.sample_ics(RARE_N, 1.0, RARE_SEED, "sphere")


@pytest.mark.parametrize("how,v", [("tol", RARE_TOL), ("dt", RARE_DT), ("dt", 0.1), ("dt", 0.2)])
def test_flags_are_rare(fresh, how, v):
    """At most 1% of 256 fresh random lanes flagged near_miss (at tol 1e-3, and at dt 0.01, 0.1
    and 0.2: where the step cannot vouch for a lane, the certificate refines it rather than flag
    it)."""
    sol = rsjax.simulate(fresh, tf=TF, **{how: v})
    flagged = np.flatnonzero(sol.near_miss)
    frac = flagged.size / RARE_N
    info = "\n".join(
        f"  lane {i}: {sol.status_names[i]} t={sol.hitting_time[i]:.6f} "
        f"entry_margin={sol.entry_margin[i]:.3e} prior_margin={sol.prior_margin[i]:.3e}"
        for i in flagged
    )
    assert frac <= RARE_MAX, (
        f"{how}={v:g}: {flagged.size}/{RARE_N} = {frac:.2%} flagged (at most {RARE_MAX:.0%}):\n{info}"
    )
    assert sol.summary()["near_miss"] == flagged.size
