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

import json
import math
import pathlib
import warnings
from typing import Any

import numpy as np

DATA = pathlib.Path(__file__).resolve().parent.parent / "data" / "oracles.json"
RTOL, ATOL = 1e-8, 1e-11  # recomputed against stored: the same solves, up to round-off

_FUNCS: dict = {}


def oracle(fn):
    _FUNCS[fn.__name__] = fn
    return fn


def key(name: str, *args) -> str:
    return "/".join([name, *map(str, args)])


def plain(v) -> Any:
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


# ---- test_dips: the dense reference (tests/helpers/dense_reference.py) -------------------------------------

from helpers.dense_reference import (  # noqa: E402  (the walk lives in its own module)
    DIPS_TF,
    NEAR,
    Ref,
    dense_reference,
)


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
    (helpers.dips.shallow_lanes), and the everywhere-dense walk is for its first dip lane."""
    from helpers import dips as D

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
