"""Oracle values: what independent solvers (SciPy's LSODA, DOP853 and Radau, diffrax's Tsit5, at
rtol 1e-10 or tighter, out to 600 s) say, for the engine to be checked against.

They depend on the equations and on these solvers' settings, never on the engine, so they are
computed once and stored in tests/data/oracles.json. ``python tests/data/regenerate.py`` recomputes
and rewrites them. A test asks the session's ``oracles`` fixture (tests/conftest.py) for a value by
name (and arguments), e.g. ``oracles("stiff_lsoda")``: the stored value by default; under
--runslow the value is recomputed here and must agree with the stored one (RTOL, ATOL, far below
any tolerance a test applies), so the stored data cannot go stale silently. A value the file lacks
is computed on the spot, with a warning that the file needs regenerating.

Every function below is the computation the tests did inline before; each returns plain JSON
(floats, lists, dicts, None for "no hit").
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
import warnings

import numpy as np

DATA = pathlib.Path(__file__).resolve().parent / "data" / "oracles.json"
RTOL, ATOL = 1e-8, 1e-11  # recomputed against stored: the same solves, up to round-off

_FUNCS: dict = {}


def oracle(fn):
    _FUNCS[fn.__name__] = fn
    return fn


def key(name: str, *args) -> str:
    return "/".join([name, *map(str, args)])


def plain(v):
    """numpy scalars and arrays as JSON-ready floats and lists."""
    if isinstance(v, dict):
        return {str(k): plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [plain(x) for x in v]
    if isinstance(v, np.ndarray):
        return plain(v.tolist())
    if isinstance(v, (np.bool_, bool)):
        return bool(v)
    if isinstance(v, (np.integer, int)):
        return int(v)
    if isinstance(v, (np.floating, float)):
        return float(v)
    return v


def assert_close(got, want, where: str, rtol: float = RTOL, atol: float = ATOL):
    """got (recomputed) against want (stored), recursively: same structure, numbers close."""
    if isinstance(want, dict):
        assert isinstance(got, dict) and sorted(got) == sorted(want), (where, sorted(got), sorted(want))
        for k in want:
            assert_close(got[k], want[k], f"{where}.{k}", rtol, atol)
    elif isinstance(want, list):
        assert isinstance(got, list) and len(got) == len(want), (where, got, want)
        for i, (g, w) in enumerate(zip(got, want)):
            assert_close(g, w, f"{where}[{i}]", rtol, atol)
    elif isinstance(want, float) or isinstance(got, float):
        assert isinstance(got, (int, float)) and isinstance(want, (int, float)), (where, got, want)
        if math.isinf(want) or math.isnan(want):
            assert got == want or (math.isnan(got) and math.isnan(want)), (where, got, want)
        else:
            assert abs(got - want) <= atol + rtol * abs(want), (
                f"{where}: recomputed {got!r}, stored {want!r}: regenerate tests/data/oracles.json"
            )
    else:
        assert got == want, (where, got, want)


class Store:
    """The stored oracle values, recomputed and compared on first use when ``recompute``."""

    def __init__(self, recompute: bool = False, path: pathlib.Path = DATA):
        self.path = path
        self.data = json.loads(path.read_text()) if path.exists() else {}
        self.recompute = recompute
        self.used: dict = {}

    def __call__(self, name: str, *args):
        k = key(name, *args)
        if k not in self.used:
            fn = _FUNCS[name]
            if k not in self.data:
                warnings.warn(
                    f"{self.path.name} has no {k!r}: computed now "
                    f"(python tests/data/regenerate.py stores it)",
                    stacklevel=2,
                )
                self.used[k] = plain(fn(*args))
            else:
                if self.recompute:
                    assert_close(plain(fn(*args)), self.data[k], k)
                self.used[k] = self.data[k]
        return self.used[k]


# ---- test_simulate ---------------------------------------------------------------------------------


def _params(**kw):
    import rsjax

    return rsjax.params(**kw)


@oracle
def paper_tsit5():
    """diffrax Tsit5 (rtol 1e-10) at the paper's point, to 600 s: [t_hit, state at the hit]."""
    import rsjax
    from rsjax import _oracles as R

    t, y = R.diffrax_hitting_time(rsjax.PAPER_X0, _params(), solver="tsit5")
    return [t, y]


def random_settings():
    """test_simulate's 12 random settings: unit-sphere ICs and gains, M, T drawn from seed 2024."""
    from helpers import unit

    rng = np.random.default_rng(2024)
    n = 12
    X = unit(rng, n)
    ku, kv = rng.uniform(1, 10, n), rng.uniform(1, 10, n)
    M, T = rng.uniform(0.5, 3, n), rng.uniform(3, 10, n)
    return X, ku, kv, M, T


@oracle
def random_settings_tsit5():
    """Tsit5 hitting times (None: not by 600 s) of the 12 random settings."""
    from rsjax import _oracles as R

    X, ku, kv, M, T = random_settings()
    return [
        R.diffrax_hitting_time(X[i], _params(k_u=ku[i], k_v=kv[i], M=M[i], T=T[i]), tf=600.0, solver="tsit5")[
            0
        ]
        for i in range(len(X))
    ]


def stiff_cases():
    """test_simulate's stiff cases: radius 5 and 10 ICs, and k_v = 20 with M T = 40."""
    from helpers import M_PAPER, T_PAPER, unit

    rng = np.random.default_rng(5)
    X = np.concatenate([unit(rng, 3, 5.0), unit(rng, 2, 10.0), [[-1.6228, -0.2072, -1.1168, 0.2390, 0.1381]]])
    kv = np.array([4.0] * 5 + [20.0])
    M = np.array([M_PAPER] * 5 + [4.0])
    T = np.array([T_PAPER] * 5 + [10.0])
    return X, kv, M, T


@oracle
def stiff_lsoda():
    """LSODA (rtol 1e-10, atol 1e-12) hitting times of the stiff cases, to 600 s."""
    from rsjax import _oracles as R

    X, kv, M, T = stiff_cases()
    return [
        R.scipy_hitting_time(
            X[i], _params(k_v=kv[i], M=M[i], T=T[i]), tf=600.0, method="LSODA", rtol=1e-10, atol=1e-12
        )[0]
        for i in range(len(X))
    ]


ORDER_TF = 30.0
SWITCH_TF = 20.0


@oracle
def order_dop853():
    """DOP853 (rtol 1e-13) state at ORDER_TF from the paper's point with eps tiny (nothing
    converges)."""
    import rsjax
    from rsjax import _oracles as R

    t, y = R.scipy_hitting_time(
        rsjax.PAPER_X0, _params(eps=1e-12), tf=ORDER_TF, method="DOP853", rtol=1e-13, atol=1e-15
    )
    assert t is None
    return y


def switch_x0():
    import rsjax

    return 0.06 * np.asarray(rsjax.PAPER_X0) / math.sqrt(2.0)  # |x0| = 0.06, hits at about 5.9 s


@oracle
def switch_dop853():
    """DOP853 (rtol 1e-10) hitting time from |x0| = 0.06 at the paper's gains, by SWITCH_TF."""
    from rsjax import _oracles as R

    return R.scipy_hitting_time(switch_x0(), _params(), tf=SWITCH_TF, method="DOP853")[0]


def corner_cases():
    from helpers import unit

    X = unit(np.random.default_rng(11), 3, 10.0)
    return X, dict(k_u=20.0, k_v=2.0, M=5.0, T=8.0)


@oracle
def corner_lsoda():
    """LSODA (rtol 1e-10) hitting times at k_u = 20, M T = 40 from radius 10, to 600 s."""
    from rsjax import _oracles as R

    X, kw = corner_cases()
    return [
        R.scipy_hitting_time(x, _params(**kw), tf=600.0, method="LSODA", rtol=1e-10, atol=1e-12)[0] for x in X
    ]


# ---- test_tolerance ----------------------------------------------------------------------------------


@oracle
def paper_lsoda():
    """LSODA (rtol 1e-10) at the paper's point, to 600 s: [t_hit, state at the hit]."""
    import rsjax
    from rsjax import _oracles as R

    t, y = R.scipy_hitting_time(rsjax.PAPER_X0, _params(), method="LSODA")
    return [t, y]


# ---- test_floquet ------------------------------------------------------------------------------------


@oracle
def floquet_fd_paper(h: float = 1e-6):
    """Central differences (DOP853, rtol 1e-12) of the one-period flow of the tracking closed loop
    around x~ = 0 at the paper's point: the monodromy, column by column."""
    from scipy.integrate import solve_ivp

    import rsjax

    p = _params()
    x0 = np.zeros(5)
    cols = []
    for i in range(5):
        e = np.zeros(5)
        e[i] = h
        ends = []
        for sgn in (1, -1):
            sol = solve_ivp(
                lambda t, s: np.stack(rsjax.closed_loop(t, rsjax.State(*s), p, switch=False)),
                (0, float(p.T)),
                x0 + sgn * e,
                method="DOP853",
                rtol=1e-12,
                atol=1e-14,
                t_eval=[float(p.T)],
            )
            ends.append(sol.y[:, -1])
        cols.append((ends[0] - ends[1]) / (2 * h))
    return np.stack(cols, axis=1)


def radau_monodromy(p, rtol=1e-11):
    """Phi(T) from scipy Radau on Phi' = A(t) Phi, each half period separately (A has kinks at T/2)."""
    import jax
    from scipy.integrate import solve_ivp

    from rsjax._floquet import jacobian

    A = jax.jit(lambda t: jacobian(t, p))

    def rhs(t, y):
        return (np.asarray(A(t)) @ y.reshape(5, 5)).reshape(-1)

    def jac(t, y):
        return np.kron(np.asarray(A(t)), np.eye(5))

    y = np.eye(5).reshape(-1)
    T = float(p.T)
    for a, b in ((0.0, T / 2), (T / 2, T)):
        sol = solve_ivp(rhs, (a, b), y, method="Radau", jac=jac, rtol=rtol, atol=1e-13)
        assert sol.success, sol.message
        y = sol.y[:, -1]
    return y.reshape(5, 5)


@oracle
def floquet_radau(k_v: float, M: float, T: float):
    """The Radau monodromy (rtol 1e-11) at (k_v, M, T), the paper's k_u."""
    return radau_monodromy(_params(k_v=k_v, M=M, T=T))


# ---- test_rosenbrock ---------------------------------------------------------------------------------

ROSENBROCK_CASES = {
    "paper": ((0.0, 0.0, 0.0, -1.0, 1.0), {}, 3.0),
    "corner": ((1.0, 0.5, -0.3, 0.2, 0.4), dict(k_u=20.0, k_v=20.0, M=4.0, T=10.0), 5.0),
}


@oracle
def rosenbrock_radau(case: str):
    """Radau (rtol 1e-12) state at tf, half period by half period (the reference's kinks at kT/2
    are never stepped over)."""
    from scipy.integrate import solve_ivp

    from rsjax import _oracles as R

    x0, kw, tf = ROSENBROCK_CASES[case]
    p = _params(**kw)
    y, t0, k = np.asarray(x0, float), 0.0, 0
    while t0 < tf - 1e-12:
        t1 = min((k + 1) * p.T / 2, tf)
        sol = solve_ivp(
            lambda t, v, first=(k % 2 == 0): R.paper_rhs(t, v, p.k_u, p.k_v, p.M, p.T, first),
            (t0, t1),
            y,
            method="Radau",
            rtol=1e-12,
            atol=1e-13,
        )
        y, t0, k = sol.y[:, -1], t1, k + 1
    return y


# ---- test_dips: the dense reference --------------------------------------------------------------
#
# scipy's LSODA at rtol 1e-10, atol 1e-12 on the paper's equations (rsjax._oracles.paper_rhs, an
# independent numpy transcription), one half period [kT/2, (k+1)T/2] at a time (the reference
# (5)-(8) has kinks there). solve_ivp detects events only at its own step ends, so a dip could
# hide between them; here every local minimum of |x^|^2 is also found (a sign change of
# d|x^|^2/dt between step ends, refined on the dense output), a minimum below eps counts as an
# entry, and every half period that comes within 1% of eps is solved again with max_step = 1e-3.
# The event is not terminal: the dip's minimum, its exit and the grid point after it are needed
# too, so the walk stops once the entering dip has been seen out.

REF_RTOL, REF_ATOL = 1e-10, 1e-12
FAR_STEP = 0.02  # LSODA's own steps are <= 0.022 s here: no two extrema of |x^| fit in one
NEAR_STEP = 1e-3  # max_step where |x^| comes within NEAR of eps
NEAR = 1e-2
DIPS_TF = 300.0
DIPS_GRID_DTS = (0.05, 0.1, 0.01)  # the steps whose grid points around the entry test_dips reads


@dataclasses.dataclass
class Ref:
    """One trajectory of the tracking closed loop (1) + (13)-(14), walked up to its first entry
    into the ball and the end of the entering dip. A stored one has no dense output: ``norms``
    holds |x^| at the grid points test_dips reads."""

    eps: float
    t_hit: float | None  # first instant with |x^| = eps, downwards (None: not by tf)
    minima: list  # (t, |x^|) of every interior local minimum walked over
    segs: list  # (t0, t1, dense output) per half period
    dip: tuple | None = None  # (t, |x^|): the entering dip's minimum
    t_exit: float | None = None  # where that dip leaves the ball again
    norms: dict = dataclasses.field(default_factory=dict)  # repr(t) -> |x^(t)|

    def norm(self, t: float) -> float:
        for a, b, s in self.segs:
            if a - 1e-12 <= t <= b + 1e-12:
                return float(np.linalg.norm(s(t)))
        if repr(float(t)) in self.norms:
            return self.norms[repr(float(t))]
        raise ValueError(f"t={t} was not integrated (nor stored)")

    @property
    def prior(self) -> list:
        return [m for t, m in self.minima if self.t_hit is None or t < self.t_hit]

    @property
    def entry_margin(self) -> float:
        return 1.0 - self.dip[1] / self.eps

    @property
    def prior_margin(self) -> float:
        return min(self.prior) / self.eps - 1.0 if self.prior else math.inf

    def to_json(self, T: float) -> dict:
        """The fields, and |x^| at both grid points of the step holding t_hit for each step in
        DIPS_GRID_DTS (what between_grid_points and the tests read)."""
        norms = {}
        if self.t_hit is not None:
            for dt in DIPS_GRID_DTS:
                for t in coarse_step(self.t_hit, dt, T):
                    try:
                        norms[repr(float(t))] = self.norm(t)
                    except ValueError:  # past the end of the walk
                        pass
        return plain(
            dict(
                eps=self.eps,
                t_hit=self.t_hit,
                minima=self.minima,
                dip=self.dip,
                t_exit=self.t_exit,
                norms=norms,
            )
        )

    @classmethod
    def from_json(cls, d: dict) -> Ref:
        return cls(
            d["eps"],
            d["t_hit"],
            [tuple(m) for m in d["minima"]],
            [],
            None if d["dip"] is None else tuple(d["dip"]),
            d["t_exit"],
            dict(d["norms"]),
        )


def coarse_step(t: float, dt: float, T: float = 6.0) -> tuple[float, float]:
    """The grid step [k h, (k+1) h] of a run at dt that contains t (h = T / n_p, as simulate)."""
    from rsjax._params import steps_per_period

    h = T / steps_per_period(T, dt)
    k = math.floor(t / h)
    return k * h, (k + 1) * h


def _half_period(y0, t0, t1, p, first: bool, max_step: float, events: bool):
    from scipy.integrate import solve_ivp
    from scipy.optimize import minimize_scalar

    from rsjax._oracles import paper_rhs

    eps2 = p.eps * p.eps

    def rhs(t, y):
        return paper_rhs(t, y, p.k_u, p.k_v, p.M, p.T, first)

    def event(t, y):
        return float(y @ y) - eps2

    event.direction = -1
    s = solve_ivp(
        rhs,
        (t0, t1),
        y0,
        method="LSODA",
        rtol=REF_RTOL,
        atol=REF_ATOL,
        max_step=max_step,
        dense_output=True,
        events=event if events else None,
    )
    if s.status != 0:
        raise RuntimeError(f"LSODA failed at t={s.t[-1]:.6g}: {s.message}")
    ts, ys = s.t, s.y.T
    g = np.einsum("ij,ij->i", ys, ys) - eps2
    dg = np.array([2.0 * (y @ rhs(t, y)) for t, y in zip(ts, ys)])

    def n2(t):
        y = s.sol(t)
        return float(y @ y)

    mins = []
    for i in np.flatnonzero((dg[:-1] < 0) & (dg[1:] >= 0)):
        r = minimize_scalar(n2, bounds=(ts[i], ts[i + 1]), method="bounded", options=dict(xatol=1e-13))
        mins.append((float(r.x), math.sqrt(r.fun)))
    return s, ts, g, mins


def dense_reference(x0, p, tf: float, near: float = NEAR) -> Ref:
    """Walk the half periods of [0, tf] to the first entry into the ball and the end of its dip.

    ``near``: half periods whose |x^| comes within this relative distance of eps are solved with
    max_step = NEAR_STEP (``near=inf``: all of them)."""
    from scipy.optimize import brentq

    import rsjax

    p = rsjax.Params(*(float(v) for v in p))
    eps = p.eps
    y = np.asarray(x0, dtype=np.float64)
    half = 0.5 * p.T
    ref = Ref(eps, None, [], [])
    k = 0
    while k * half < tf - 1e-12:
        t0, t1 = k * half, min((k + 1) * half, tf)
        first = k % 2 == 0
        # a first pass on LSODA's own steps; where |x^| (at a step end or a local minimum) comes
        # within `near` of eps, the half period is solved again with max_step and the event
        s, ts, g, mins = _half_period(y, t0, t1, p, first, FAR_STEP, events=False)
        lowest = min([m for _, m in mins] + [math.sqrt(max(v + eps * eps, 0.0)) for v in g])
        if lowest < eps * (1.0 + near):
            s, ts, g, mins = _half_period(y, t0, t1, p, first, NEAR_STEP, events=True)
        ref.segs.append((t0, t1, s.sol))
        ref.minima += mins

        def gf(t, _s=s):
            v = _s.sol(t)
            return float(v @ v) - eps * eps

        if ref.t_hit is None:
            cand = list(s.t_events[0][:1]) if s.t_events else []  # seen at the step ends
            for tm, m in mins:  # a dip that starts and ends inside one step
                if m < eps:
                    j = int(np.searchsorted(ts, tm)) - 1
                    if g[j] > 0:
                        cand.append(brentq(gf, ts[j], tm, xtol=1e-14))
                    break
            if cand:
                ref.t_hit = float(min(cand))
        if ref.t_hit is not None and ref.dip is None:
            after = [mm for mm in mins if mm[0] > ref.t_hit]
            if after:
                ref.dip = after[0]
        if ref.dip is not None and ref.t_exit is None and ref.dip[1] < eps:
            up = [j for j in np.flatnonzero(ts > ref.dip[0]) if g[j] > 0]
            if up:  # (the dip's minimum may lie in the previous half period)
                ref.t_exit = brentq(gf, max(ref.dip[0], t0), ts[up[0]], xtol=1e-14)
        y = s.y[:, -1]
        k += 1
        if ref.t_exit is not None:
            break
    return ref


def dips_ics():
    """test_dips' 512 seeded initial conditions on the unit sphere."""
    import rsjax

    return rsjax.sample_ics(512, 1.0, 0, "sphere")


@oracle
def dips_lane(i: int, near: float = NEAR):
    """The dense reference of test_dips' lane i at the paper's point, to 300 s (near=inf: with
    max_step 1e-3 on every half period)."""
    return dense_reference(dips_ics()[int(i)], _params(), DIPS_TF, near=float(near)).to_json(6.0)


GRAZE_LANE, GRAZE_TF = 1, 6.0
GRAZE_MARGIN, GENEROUS = 1e-6, 0.015


@oracle
def dips_graze():
    """eps at the first local minimum m1 of |x^| of lane GRAZE_LANE (found by a walk with eps =
    1e-3): entering it by 1e-6 and 1.5%, missing it by 1e-6 and 1.5%. Returns the probe and the
    four references."""
    x0 = dips_ics()[GRAZE_LANE]
    p = _params()
    probe = dense_reference(x0, p._replace(eps=1e-3), GRAZE_TF)
    _t1, m1 = probe.minima[0]
    eps = m1 / (1 + np.array([-GRAZE_MARGIN, GRAZE_MARGIN, -GENEROUS, GENEROUS]))
    refs = [dense_reference(x0, p._replace(eps=e), GRAZE_TF) for e in eps]
    return dict(probe=probe.to_json(6.0), eps=eps, refs=[r.to_json(6.0) for r in refs])


@oracle
def dips_last_step_entry(eps: float = 0.08875, tf: float = 0.5):
    """First t with |x^(t)| < eps from (0.1, 0, 0, 0, 0) with 60 steps per period's gains, by DOP853
    at rtol 1e-12 with max_step 1e-4 (no dip hides)."""
    from scipy.integrate import solve_ivp

    from rsjax._oracles import paper_rhs

    p = _params(eps=eps)
    x0 = np.array([0.1, 0.0, 0.0, 0.0, 0.0])

    def rhs(t, y):
        return paper_rhs(t, y, float(p.k_u), float(p.k_v), float(p.M), float(p.T), True)

    def ev(t, y):
        return float(y @ y) - float(p.eps) ** 2

    ev.terminal, ev.direction = True, -1
    sol = solve_ivp(rhs, (0.0, tf), x0, method="DOP853", rtol=1e-12, atol=1e-14, max_step=1e-4, events=ev)
    return float(sol.t_events[0][0])


# ---- the stored set ----------------------------------------------------------------------------------


def all_keys():
    """(name, args) of every stored value."""
    keys = [
        ("paper_tsit5", ()),
        ("random_settings_tsit5", ()),
        ("stiff_lsoda", ()),
        ("order_dop853", ()),
        ("switch_dop853", ()),
        ("corner_lsoda", ()),
        ("paper_lsoda", ()),
        ("floquet_fd_paper", ()),
        ("floquet_radau", (10.0, 3.0, 8.0)),
        ("rosenbrock_radau", ("paper",)),
        ("rosenbrock_radau", ("corner",)),
        ("dips_graze", ()),
        ("dips_last_step_entry", ()),
    ]
    return keys


def regenerate(names=()):
    """Recompute the stored values (all, or those whose key starts with one of ``names``) and
    rewrite tests/data/oracles.json. test_dips' lanes are the ones its engine search singles out
    (test_dips.shallow_lanes), and the everywhere-dense walk is for its first dip lane."""
    import test_dips as D

    data = json.loads(DATA.read_text()) if DATA.exists() else {}
    if not names:
        data = {}

    def want(n, *a):
        return not names or any(key(n, *a).startswith(s) for s in names)

    def put(n, *a):
        k = key(n, *a)
        if want(n, *a) or k not in data:
            print(f"computing {k} ...", flush=True)
            data[k] = plain(_FUNCS[n](*a))
        return data[k]

    for n, a in all_keys():
        put(n, *a)
    lanes = D.shallow_lanes(dips_ics())
    refs = {i: Ref.from_json(put("dips_lane", i)) for i in lanes}
    put("dips_lane", D.dense_everywhere_lane(refs), "inf")
    DATA.parent.mkdir(exist_ok=True)
    DATA.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
    print(f"wrote {len(data)} values to {DATA}")
