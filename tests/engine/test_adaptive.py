"""simulate(tol=) on the per-lane adaptive path (rsjax._engine._adaptive_lane, _adaptive, _tol), and the
near-miss contract of tol and dt on lanes built to be hard: every hitting time is within its
accuracy of the exact solution, or flagged ``near_miss``.

The lanes (tests/data/adaptive_lanes.json, made by tests/data/make_adaptive_lanes.py, see there):
6 initial conditions (the paper's and 5 on the unit sphere) at the paper's gains, M and T, with
minima m_k of |x^(t)| chosen near 20, 90, 170 and 280 s (every earlier minimum above 1.01 m_k), and
8 more (the hardest ICs of tests/data/near_miss_lanes.json) with the minimum nearest 0.05 (the
paper's eps; 110..300 s). Per chosen minimum and margin in 3e-5 (below the default
near_miss_margin 1e-4: flagged or right), 2e-4, 5e-4, 1e-3, 3e-3, 1e-2, a near-tangent lane
(eps = m_k / (1 + margin): the pass stays outside, the hit is a later dip about T/2 on) and a
shallow-dip lane (eps = m_k / (1 - margin): it enters). Each has a
dense reference: SciPy's DOP853 at rtol 1e-12 of the tracking closed loop (1) + (13)-(14) with
the reference (5)-(8) (rsjax._oracles.paper_rhs, checked here against the paper's equations),
restarted at every kT/2, max_step 0.001 s on the half periods near eps. No SciPy runs here.

The horizon TF = 283.5 s falls between the pass near 282 s and the later dip near 285 s of the
lanes built on the last minima: there the right status of a near-tangent lane is not_converged,
so a wrong entry shows in the status too. (tol 1e-3 runs in one call with 256 random lanes, to
RARE_TF = 600 s for their flag rate; there every lane's right status is converged.)

Cost: one simulate call per setting on all the lanes at once. The default run uses the lanes of the
CORE_ICS (144 lanes); --runslow adds the same checks on all 384.
"""

from __future__ import annotations

import json
import math

import helpers
import numpy as np
import pytest
from helpers import CompileCounter

# the near-miss contract check and its table of lanes (also test_near_miss's), on the same fields of
# its Lanes (ic, kind, t, conv, entry, prior, n)
from helpers.lanes import check_contract as contract
from helpers.lanes import table
from hypothesis import given, settings
from hypothesis import strategies as st

import rsjax
from rsjax import _engine
from rsjax._oracles import paper_reference, paper_rhs

DATA = helpers.DATA / "adaptive_lanes.json"
TF = 283.5
CORE_ICS = (0, 1, 6, 8, 10, 12)  # the paper's IC, one more; two of each hard kind of near_miss_lanes
TOLS = (1e-2, 1e-3, 1e-5)
# simulate(dt=...)'s stated accuracy (tests/engine/test_near_miss.py: 0.02 s at dt 0.05 and 0.1;
# tests/engine/test_dips.py: 1e-3 s at dt 0.01), at the default near_miss_margin
DT_ACC = {0.01: 1e-3, 0.05: 0.02, 0.1: 0.02, 0.2: 0.02}
DELTA = rsjax.Options.near_miss_margin
# lanes whose margins are 10x the near-miss margin are decided by the integration at these
# settings (its error in |x^| is far below 1e-3 eps): they must come out unflagged, or flagging
# everything would pass the contract. Not at dt 0.05 and 0.1: there RK4's own error in |x^| is
# ~1e-3..2e-3 eps at the lanes' smallest eps (0.016; it enters a pass 1e-3 outside, rightly flagged)
CLEAR_MARGIN = 1e-3
# where the fixed step's error can pass the watched window (Options.screen (h / T)^4 >= 2.5%)
EVERY_LANE_CHECKED = {("dt", 0.2)}
CLEAR_SETTINGS = {("tol", 1e-2), ("tol", 1e-3), ("tol", 1e-5), ("tol", 1e-8), ("dt", 0.01)}
FINE_TOL, FINE_LANES_T = 1e-8, 30.0  # tol 1e-8 on the lanes built on the first minima (~20 s)
RARE_N, RARE_SEED, RARE_TOL, RARE_MAX, RARE_TF = 256, 2028, 1e-3, 0.02, 600.0
PAPER_TOL = 1e-6
PROP_TF, PROP_EPS = 100.0, 0.3  # most lanes converge by then (gains up to 6 stay on RK4's fast path)


class Lanes:
    """The stored lanes (those ``keep`` selects) as arrays, with the reference's status at ``tf``."""

    def __init__(self, data: dict, keep=None, tf: float = TF):
        raw = data["lanes"] if keep is None else [d for d in data["lanes"] if keep(d)]
        self.settings, self.params, self.raw = data["settings"], data["params"], raw
        self.n = len(raw)
        self.ic = np.array([d["ic"] for d in raw])
        self.x0 = np.array([d["x0"] for d in raw], np.float64)
        self.eps = np.array([d["eps"] for d in raw])
        self.kind = [d["kind"] for d in raw]
        self.margin = np.array([d["margin"] for d in raw])
        t = np.array([d["ref"]["t_hit"] for d in raw], np.float64)
        self.t_ref = t
        self.conv = t <= tf
        self.t = np.where(self.conv, t, np.nan)
        self.entry = np.array([d["ref"]["entry_margin"] for d in raw], np.float64)
        self.prior = np.array(
            [np.inf if d["ref"]["prior_margin"] is None else d["ref"]["prior_margin"] for d in raw]
        )
        # the smallest margin that decides the lane's hitting time before tf
        self.low = np.where(self.conv, np.fmin(self.entry, self.prior), self.prior)

    def p(self):
        return rsjax.params(eps=self.eps)


ALL = json.loads(DATA.read_text())


@pytest.fixture(scope="module")
def sets():
    return {
        "core": Lanes(ALL, lambda d: d["ic"] in CORE_ICS),
        "core600": Lanes(ALL, lambda d: d["ic"] in CORE_ICS, RARE_TF),  # the combined call's horizon
        "all": Lanes(ALL),
        "fine": Lanes(ALL, lambda d: d["ic"] < 2 and d["t_min"] < FINE_LANES_T),
    }


@pytest.fixture(scope="module")
def rare_x0():
    return rsjax.sample_ics(RARE_N, 1.0, RARE_SEED, "sphere")


@pytest.fixture(scope="module")
def runs(sets, rare_x0):
    """simulate once per (lane set, "tol"/"dt", value). ("core", "tol", 1e-3) runs in one call with the
    RARE_N random lanes (eps 0.05) after the core lanes, to RARE_TF: that call also gives the flag
    rate, and (400 lanes, 200 per device) a kernel capacity other than the halves' (tested
    bit-identical)."""
    cache = {}

    def run(which, how, v):
        if (which, how, v) not in cache:
            ln = sets[which]
            if (which, how, v) == ("core", "tol", RARE_TOL):
                x0 = np.vstack([ln.x0, rare_x0])
                eps = np.concatenate([ln.eps, np.full(RARE_N, rsjax.PAPER_VALUES["eps"])])
                cache[which, how, v] = rsjax.simulate(x0, rsjax.params(eps=eps), tf=RARE_TF, tol=v)
            else:
                cache[which, how, v] = rsjax.simulate(ln.x0, ln.p(), tf=TF, **{how: v})
        return cache[which, how, v]

    return run


def first(sol, n):
    """The first n trajectories of a Solution (the lanes of a combined call)."""
    return sol._pick(np.s_[:n])


def check_contract(sol, ln, bound, what, clear: bool):
    """test_near_miss's contract (every unflagged lane within bound, statuses agreeing), and: the
    lanes the integration decides (margins >= CLEAR_MARGIN) unflagged where ``clear``; most hard
    lanes unflagged (so that flagging them all fails)."""
    contract(sol, ln, bound, what)
    flagged = np.asarray(sol.near_miss, bool)
    if clear:
        over = np.flatnonzero(flagged & (ln.low >= CLEAR_MARGIN))
        assert over.size == 0, f"{what}: lanes with margins >= {CLEAR_MARGIN:g} flagged:\n" + table(
            sol, ln, over
        )
    assert (~flagged & (ln.low < 1e-3)).sum() >= ln.n // 4, f"{what}: {int(flagged.sum())}/{ln.n} flagged"


# ---- the lanes and their reference -------------------------------------------------------------------


def test_paper_rhs_is_the_papers_loop():
    """rsjax._oracles.paper_rhs, on which the references rest, is (1) with (13)-(14) and (5)-(8),
    transcribed here again from the paper, at random states and times on both half periods."""
    rng = np.random.default_rng(5)
    p = rsjax.PAPER_VALUES
    ku, kv, M, T = p["k_u"], p["k_v"], p["M"], p["T"]
    for _ in range(50):
        y = rng.normal(size=5)
        t = rng.uniform(0, 60.0)
        x, yy, z1, z2, z3 = y
        ph = t % T
        s = M * math.sin(4 * math.pi * t / T)
        a = (1 - math.cos(4 * math.pi * t / T)) * M * T / (4 * math.pi)
        ur, vr, xr, yr = (s, 0.0, a, 0.0) if ph < T / 2 else (0.0, s, 0.0, a)
        P = z1 + x * z2 + yy * z3
        u = ur - vr * P - ku * (x - xr)  # (13): u~ = -v_r P - k_u x_e
        v = vr - kv * (yy - yr + x * P)  # (14): v~ = -k_v (y_e + x P)
        want = [u, v, x * v, x * x * v, x * yy * v]  # (1)
        got = paper_rhs(t, y, ku, kv, M, T, ph < T / 2)
        np.testing.assert_allclose(got, want, rtol=1e-14, atol=1e-14)


def test_lanes_are_what_they_claim(sets):
    """Each lane's eps sits at its margin from the chosen minimum; a dip lane enters by that margin
    at that minimum, a near-tangent one passes it outside by that margin and enters at least T/4
    later; the ICs are the generator's; both kinds, all margins, both statuses at TF are present;
    no reference hitting time is within 0.5 s of TF (the status there is decided)."""
    ln = sets["all"]
    s, T = ln.settings, ln.params["T"]
    assert ln.params == {**{k: float(v) for k, v in rsjax.PAPER_VALUES.items()}, "eps": ln.params["eps"]}
    x0 = np.vstack(
        [
            np.asarray(rsjax.PAPER_X0, float)[None],
            rsjax.sample_ics(s["n_ics"] - 1, 1.0, s["seed"], "sphere"),
            rsjax.sample_ics(s["extra_n"], 1.0, s["extra_seed"], "sphere")[s["extra"]],
        ]
    )
    np.testing.assert_array_equal(ln.x0, x0[[d["ic"] for d in ln.raw]])
    assert s["lsoda_check"]["max_t_hit_diff"] < 1e-9  # DOP853 against LSODA on the same walks
    for j, d in enumerate(ln.raw):
        sign = 1.0 if d["kind"] == "tangent" else -1.0
        assert math.isclose(d["eps"] * (1 + sign * d["margin"]), d["m"], rel_tol=1e-14), d
        r = d["ref"]
        assert r["t_hit"] is not None
        if d["kind"] == "dip":
            # (the walk's minimum and the refined one agree to ~1e-11 eps)
            assert abs(r["entry_margin"] - d["margin"]) < 1e-9, (j, r)
            assert abs(r["dip"][0] - d["t_min"]) < 1e-3, (j, r)
            # every earlier minimum above (1 + clear) m: outside, if closer for the 1% dips
            assert r["prior_margin"] >= max((1 + s["clear"]) * (1 - d["margin"]) - 1 - 1e-8, 0.0), (j, r)
        else:
            assert abs(r["prior_margin"] - d["margin"]) < 1e-9, (j, r)
            assert r["t_hit"] > d["t_min"] + T / 4, (j, r)
            assert r["entry_margin"] > 0 and r["dip"][1] < d["eps"], (j, r)
        assert abs(r["t_hit"] - TF) > 0.5, (j, r)
    assert (
        sorted(set(ln.margin)) == sorted(s["margins"])
        and min(ln.margin) < DELTA < 2 * DELTA <= sorted(set(ln.margin))[1]
    )
    assert {"tangent", "dip"} == set(ln.kind)
    assert ln.conv.sum() > ln.n // 2 and (~ln.conv).sum() >= 12
    extra = [d for d in ln.raw if d["ic"] >= s["n_ics"]]  # built at the paper's eps
    assert len(extra) == 12 * len(s["extra"]) and all(abs(d["m"] / s["extra_eps"] - 1) < 0.05 for d in extra)
    assert (~sets["core"].conv).sum() >= 6


# ---- the contract ------------------------------------------------------------------------------------


def _contract_settings():
    out = []
    for which in ("core", "all"):
        marks = [pytest.mark.slow] if which == "all" else []
        out += [pytest.param(which, "tol", v, marks=marks, id=f"{which}-tol{v:g}") for v in TOLS]
        out += [pytest.param(which, "dt", v, marks=marks, id=f"{which}-dt{v:g}") for v in DT_ACC]
    return out


@pytest.mark.parametrize("which,how,v", _contract_settings())
def test_contract(sets, runs, which, how, v):
    """Every unflagged lane within tol (or dt's stated accuracy) of the dense reference, with the
    reference's status at TF; the lanes with margins >= 1e-3 unflagged (with tol, and at dt 0.01)."""
    ln = sets[which]
    sol = runs(which, how, v)
    if sol.shape[0] != ln.n:  # the combined call, to RARE_TF
        ln, sol = sets[which + "600"], first(sol, ln.n)
    bound = v if how == "tol" else DT_ACC[v]
    if (how, v) in EVERY_LANE_CHECKED:
        # every lane is checked against the pair there, its margins' error taken as wide as the
        # step's: the hard lanes (margins < 1e-3) may all be flagged, but none may be wrong
        contract(sol, ln, bound, f"{which} {how}={v:g}")
        return
    check_contract(sol, ln, bound, f"{which} {how}={v:g}", (how, v) in CLEAR_SETTINGS)


def test_contract_at_tol_1e8(sets, runs):
    """tol = 1e-8 on the lanes built on the first minima (~20 s) of two ICs: every unflagged lane
    within 1e-8 s of the reference (whose own error is ~1e-11 s: DOP853 against LSODA)."""
    ln = sets["fine"]
    assert ln.n == 24
    check_contract(runs("fine", "tol", FINE_TOL), ln, FINE_TOL, f"tol={FINE_TOL:g}", clear=True)


def test_flags_are_rare_on_random_lanes(runs, sets, rare_x0):
    """tol 1e-3 at the paper's point on 256 random ICs on the unit sphere, to 600 s (run in one call
    with the core lanes): at most 2% flagged, and the flag count is what summary() reports."""
    sol = runs("core", "tol", RARE_TOL)
    n = sets["core"].n
    rare = sol._pick(np.s_[n:])
    np.testing.assert_array_equal(rare.initial_state, rare_x0)
    flagged = np.flatnonzero(rare.near_miss)
    assert flagged.size <= RARE_MAX * RARE_N, f"{flagged.size}/{RARE_N} flagged: " + ", ".join(
        f"{i} (entry {rare.entry_margin[i]:.2e}, prior {rare.prior_margin[i]:.2e})" for i in flagged
    )
    assert rare.summary()["near_miss"] == flagged.size
    assert rare.converged.sum() >= 0.9 * RARE_N  # a meaningful sample: most reach the ball


def test_paper_point_at_tol_1e6(oracle):
    """The paper's point (18) at tol 1e-6 against LSODA (rtol 1e-10): within 1e-6 s, unflagged."""
    t_ref = oracle("paper_lsoda")[0]
    sol = rsjax.simulate(rsjax.PAPER_X0, tol=PAPER_TOL)
    assert sol.status_names[()] == "converged" and not bool(sol.near_miss)
    assert abs(float(sol.hitting_time) - t_ref) <= PAPER_TOL, (float(sol.hitting_time), t_ref)


# ---- the engine's program and batch ------------------------------------------------------------------


def test_no_recompiles_on_new_ics_gains_sizes_tols(runs):
    """Once both kernel capacities have run (the combined tol 1e-3 call: 200 lanes per device; the
    paper's point: one), new ICs, gains, eps, batch sizes, horizons and tolerances build no engine
    program (rsjax._engine.compiles()); a repeat of the same sizes compiles nothing in XLA at all
    (tests/engine/test_adaptive_bugs.py: a new size still compiles small host-side programs)."""
    runs("core", "tol", RARE_TOL)
    rsjax.simulate(rsjax.PAPER_X0, tol=1e-3, tf=10.0)
    before = _engine.compiles()
    rng = np.random.default_rng(9)

    def batch(n, tol, tf):
        x0 = rsjax.sample_ics(n, float(rng.uniform(0.3, 1.5)), int(rng.integers(1000)), "sphere")
        p = rsjax.params(
            k_u=rng.uniform(0.5, 20.0, n), k_v=rng.uniform(0.5, 20.0, n), eps=rng.uniform(0.03, 0.2, n)
        )
        sol = rsjax.simulate(x0, p, tf=tf, tol=tol)
        assert sol.shape == (n,)

    cases = ((1, 1e-2, 40.0), (7, 1e-4, 30.0), (300, 1e-7, 12.0), (130, 3e-3, 25.0))
    for case in cases:
        batch(*case)
    assert _engine.compiles() == before, f"{_engine.compiles() - before} new engine programs"
    with CompileCounter() as cc:
        for n, tol, tf in cases:
            batch(n, tol * 3.0, tf + 5.0)
    assert cc.n == 0, f"XLA compiled {cc.names}"


FIELDS = (
    "status",
    "hitting_time",
    "final_state",
    "entry_margin",
    "prior_margin",
    "near_miss",
    "period_norms",
)


def test_split_batch_is_bit_identical(runs, sets, rare_x0):
    """The combined tol 1e-3 call (core lanes + random lanes, 400) and the two halves run on their own
    (another kernel capacity, other neighbours, other refinements) agree bit for bit."""
    ln = sets["core"]
    whole = runs("core", "tol", RARE_TOL)
    eps = np.concatenate([ln.eps, np.full(RARE_N, rsjax.PAPER_VALUES["eps"])])
    x0 = np.vstack([ln.x0, rare_x0])
    cut = 157  # splits the random lanes too
    parts = [
        rsjax.simulate(x0[s], rsjax.params(eps=eps[s]), tf=RARE_TF, tol=RARE_TOL)
        for s in (np.s_[:cut], np.s_[cut:])
    ]
    for f in FIELDS:
        got = np.concatenate([np.asarray(getattr(p, f)) for p in parts])
        np.testing.assert_array_equal(got, np.asarray(getattr(whole, f)), err_msg=f)


def test_lyapunov_never_rises(runs, sets):
    """V = |x~|^2 / 2 is non-increasing along the exact solution (Section II). At t = kT the
    reference (5)-(8) has x_r = y_r = 0, so V(kT) = |x^(kT)|^2 / 2 = period_norms^2 / 2: along
    every trajectory of the combined tol 1e-3 call it does not rise (beyond 1e-6 relative), starts
    below V(0), and V at the hitting time (final_state, the reference there) is below V at the last
    period boundary before it."""
    sol = runs("core", "tol", RARE_TOL)
    p = rsjax.PAPER_VALUES
    T, M = p["T"], p["M"]
    v0 = 0.5 * (np.asarray(sol.initial_state) ** 2).sum(axis=1)
    vk = 0.5 * np.asarray(sol.period_norms) ** 2
    slack = 1e-6
    checked = 0
    for i in range(sol.shape[0]):
        row = vk[i][np.isfinite(vk[i])]
        seq = np.concatenate([[v0[i]], row])
        assert np.all(np.diff(seq) <= slack * seq[:-1]), (i, seq)
        checked += row.size
        if sol.converged[i]:
            t = float(sol.hitting_time[i])
            x = np.asarray(sol.final_state[i])
            _, _, xr, yr = paper_reference(t, M, T, (t % T) < T / 2)
            v_hit = 0.5 * ((x[0] - xr) ** 2 + (x[1] - yr) ** 2 + (x[2:] ** 2).sum())
            k = int(t // T)
            v_before = v0[i] if min(k, row.size) == 0 else row[min(k, row.size) - 1]
            assert v_hit <= v_before * (1 + slack), (i, t, v_hit, v_before)
    assert checked > 1000


@settings(max_examples=3, deadline=None)
@given(
    k_u=st.floats(0.5, 6.0),
    k_v=st.floats(0.5, 6.0),
    radius=st.floats(0.5, 1.5),
    seed=st.integers(0, 10_000),
)
def test_property_tol_against_fixed_step(k_u, k_v, radius, seed):
    """Over gains and ICs: simulate(tol=1e-4) against simulate(dt=0.01), an independent integrator
    (RK4 on a fixed grid; its stated accuracy 1e-3 s): where neither is flagged, the statuses agree
    and the hitting times are within 1e-4 + 1e-3 s; every hitting time lies on the ball (|x^| = eps
    to 1e-6 relative) and in [0, tf]."""
    x0 = rsjax.sample_ics(4, radius, seed, "sphere")
    p = rsjax.params(k_u=k_u, k_v=k_v, eps=PROP_EPS)
    a = rsjax.simulate(x0, p, tf=PROP_TF, tol=1e-4)
    b = rsjax.simulate(x0, p, tf=PROP_TF, dt=0.01)
    both = ~np.asarray(a.near_miss) & ~np.asarray(b.near_miss)
    np.testing.assert_array_equal(a.status[both], b.status[both])
    c = both & a.converged
    np.testing.assert_allclose(a.hitting_time[c], b.hitting_time[c], rtol=0, atol=1.1e-3)
    conv = a.converged
    assert np.all((a.hitting_time[conv] >= 0) & (a.hitting_time[conv] <= PROP_TF))
    r = np.linalg.norm(a.final_state[conv], axis=1) / PROP_EPS
    np.testing.assert_allclose(r, 1.0, atol=1e-6)


@pytest.mark.parametrize("tol", (1e-2, 1e-5))
def test_the_certificate_alone_keeps_the_contract(sets, tol):
    """With a near-miss margin of 1e-12 the fixed rule flags almost nothing: what keeps every
    unflagged hitting time within tol on the core lanes (margins down to 3e-5 of eps, both kinds)
    is the second run and the refinements of rsjax._engine._tol alone."""
    ln = sets["core"]
    opts = rsjax.Options(near_miss_margin=1e-12)
    sol = rsjax.simulate(ln.x0, ln.p(), tf=TF, tol=tol, options=opts)
    contract(sol, ln, tol, f"tol={tol:g}, near_miss_margin=1e-12")
    # and it is not by flagging: most of the hardest lanes are answered
    flagged = np.asarray(sol.near_miss, bool)
    assert (~flagged & (ln.low < 1e-3)).sum() >= ln.n // 4


def test_an_attempt_costs_more_operations_with_more_stages_and_with_records():
    # the bench's attempt_hlo_ops: one lane's attempt lowered, its operations counted (DOP853's
    # twelve stages against DOPRI5's six; the records add the peaks and the effort)
    from rsjax._engine._adaptive import attempt_ops
    from rsjax._reference import PAPER

    dop853, dopri5 = attempt_ops("dop853", PAPER), attempt_ops("dopri5", PAPER)
    assert 1.4 * dopri5 < dop853 < 2.5 * dopri5
    assert attempt_ops("dop853", PAPER, records=True) > dop853
