"""Tests of rsjax.simulate against independent adaptive reference solves (rsjax._oracles; their
values are stored, see tests/helpers/oracles.py).

Engine compilations are keyed by (Options, flat batch size); the tests reuse a few batch sizes
(1, 6, 12) so the file compiles only a handful of times.
"""

import json
import math

import jax
import numpy as np
import pytest
from helpers import EPS, M_PAPER, PAPER_HITTING_TIME, T_PAPER, CompileCounter, oracles, unit
from hypothesis import given, settings
from hypothesis import strategies as st

import rsjax
from rsjax import _engine
from rsjax import _oracles as R

SOLUTION_ARRAYS = (
    "status",
    "hitting_time",
    "final_state",
    "max_norm",
    "peak_u",
    "peak_v",
    "effort",
    "period_norms",
    "horizon",
    "initial_state",
)


# ---- the paper's point ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def paper_ref(oracle):
    t, y = oracle("paper_tsit5")  # diffrax Tsit5 at rtol 1e-10
    assert t is not None
    return t, np.asarray(y)


@pytest.fixture(scope="module")
def paper_sol(paper_solution):
    return paper_solution  # rsjax.simulate(rsjax.PAPER_X0), shared by the session (conftest)


def test_paper_point(paper_sol, paper_ref):
    assert paper_sol.shape == ()
    assert paper_sol.status_names[()] == "converged"
    assert abs(float(paper_sol.hitting_time) - paper_ref[0]) < 1e-3
    assert abs(float(paper_sol.hitting_time) - PAPER_HITTING_TIME) < 1e-3
    np.testing.assert_allclose(paper_sol.final_state, paper_ref[1], atol=1e-5)


# ---- random initial conditions and settings -------------------------------------------------------


def test_random_settings_match_tsit5(oracle):
    X, ku, kv, M, T = oracles.random_settings()
    n, tf = len(X), 600.0
    sol = rsjax.simulate(X, rsjax.params(k_u=ku, k_v=kv, M=M, T=T), tf=tf)
    assert sol.shape == (n,)
    compared = 0
    for i, t_ref in enumerate(oracle("random_settings_tsit5")):  # Tsit5 to tf, rtol 1e-10
        if t_ref is None:
            assert sol.status_names[i] == "not_converged", (i, sol.hitting_time[i])
            continue
        assert sol.status_names[i] == "converged", (i, t_ref)
        assert abs(sol.hitting_time[i] - t_ref) < 0.02, (i, sol.hitting_time[i], t_ref)
        compared += 1
    assert compared >= 4  # the seed gives 7 converging cases out of 12


# ---- stiff cases ----------------------------------------------------------------------------------

# radius 5 and 10 ICs at the paper's gains, and the last case: k_v = 20, M T = 40
_stiff_cases = oracles.stiff_cases


@pytest.fixture(scope="module")
def stiff_sol():
    X, kv, M, T = _stiff_cases()
    return rsjax.simulate(X, rsjax.params(k_v=kv, M=M, T=T), tf=600.0)


@pytest.mark.parametrize("i", range(6))
def test_stiff_cases_match_lsoda(stiff_sol, oracle, i):
    t_ref = oracle("stiff_lsoda")[i]  # LSODA at rtol 1e-10, atol 1e-12, to 600 s
    status = stiff_sol.status_names[i]
    assert status != "failed"
    assert t_ref is not None, "the reference should converge for these cases"
    assert status == "converged"
    assert abs(stiff_sol.hitting_time[i] - t_ref) < 0.02, (stiff_sol.hitting_time[i], t_ref)


@pytest.mark.slow
def test_stiff_case_matches_kvaerno5(stiff_sol):
    X, kv, M, T = _stiff_cases()
    i = 5
    t_ref, _ = R.diffrax_hitting_time(
        X[i], rsjax.params(k_v=kv[i], M=M[i], T=T[i]), tf=600.0, solver="kvaerno5"
    )
    assert abs(stiff_sol.hitting_time[i] - t_ref) < 0.02, (stiff_sol.hitting_time[i], t_ref)


# ---- order of the fixed-step methods --------------------------------------------------------------

# Steps per period T: h = T/600 .. T/4800. Coarser steps (T/150, T/300) are not plain fixed steps at
# the paper's point: the closed-loop Jacobian's spectral radius reaches 36 near t = 1.5 (the
# engine's bound says 75), so with stiff_limit = 1 the engine splits those steps into substeps,
# which is by design but is no longer the method's order. The test checks that every run below is
# the plain fixed-step method (same result as rsjax.step in a loop) before fitting the slope.
ORDER_NS = (600, 1200, 2400, 4800)
ORDER_TF = oracles.ORDER_TF  # 30 s


@pytest.fixture(scope="module")
def order_ref(oracle):
    # eps tiny: nothing converges before tf = 30, the state at the horizon is compared (DOP853 at
    # rtol 1e-13)
    return np.asarray(oracle("order_dop853"))


def _plain_steps(method, n, p):
    jnp = jax.numpy
    h = T_PAPER / n

    def body(k, s):
        return rsjax.step(s, k * h, h, p, rsjax.PAPER, method)[0]

    s0 = rsjax.State(*(jnp.asarray(a, dtype=jnp.float64) for a in rsjax.PAPER_X0))
    out = jax.jit(lambda s: jax.lax.fori_loop(0, int(round(ORDER_TF / h)), body, s))(s0)
    return np.array(out)


def _order_slope(method, ref):
    p = rsjax.params(eps=1e-12)
    errs = []
    for n in ORDER_NS:
        sol = rsjax.simulate(
            rsjax.PAPER_X0, p, tf=ORDER_TF, options=rsjax.Options(method=method, steps_per_period=n)
        )
        assert sol.status_names[()] == "not_converged", (method, n, sol.status_names[()])
        assert float(sol.horizon) == pytest.approx(ORDER_TF, abs=1e-9)
        np.testing.assert_allclose(sol.final_state, _plain_steps(method, n, p), rtol=0, atol=1e-12)
        errs.append(np.abs(sol.final_state - ref).max())
    h = T_PAPER / np.asarray(ORDER_NS)
    return np.polyfit(np.log(h), np.log(errs), 1)[0], errs


@pytest.mark.parametrize(
    "method, order",
    [
        ("rk4", 4),
        ("heun", 2),
        ("euler", 1),
    ],
)
def test_convergence_order(method, order, order_ref):
    slope, errs = _order_slope(method, order_ref)
    assert abs(slope - order) < 0.3, (slope, errs)


def test_euler_divergence_check_uses_end_of_step_reference():
    # Plain Euler steps (rsjax.step) from the paper's point with T/1200: V stays below
    # V(0) (1 + 3.8e-7) on [0, 30], far inside the engine's divergence tolerance
    # (EngineConfig.v_rtol), so the engine must not call the lane failed.
    n = 1200
    h = T_PAPER / n
    p = rsjax.params(eps=1e-12)
    jnp = jax.numpy

    def body(k, carry):
        s, vmax = carry
        s = rsjax.step(s, k * h, h, p, rsjax.PAPER, "euler")[0]
        V = rsjax.lyapunov(s, rsjax.reference_values(rsjax.PAPER, (k + 1) * h, M_PAPER, T_PAPER))
        return s, jnp.maximum(vmax, V)

    s0 = rsjax.State(*(jnp.asarray(a, dtype=jnp.float64) for a in rsjax.PAPER_X0))
    V0 = float(rsjax.lyapunov(s0, rsjax.reference_values(rsjax.PAPER, 0.0, M_PAPER, T_PAPER)))
    _, Vmax = jax.jit(lambda s: jax.lax.fori_loop(0, int(round(30.0 / h)), body, (s, V0)))(s0)
    Vmax = float(Vmax)
    assert Vmax <= V0 * (1 + 1e-6) and 1e-6 < _engine.EngineConfig.v_rtol
    sol = rsjax.simulate(
        rsjax.PAPER_X0, p, tf=30.0, options=rsjax.Options(method="euler", steps_per_period=n)
    )
    assert sol.status_names[()] == "not_converged"


# ---- V is non-increasing ----------------------------------------------------------------------------

V_TF = oracles.SWITCH_TF  # 20 s


@jax.jit
def _lyapunov_along(t, s):
    """V along a stored trajectory: one compile for all of the examples below (computed op by op,
    each trajectory length would compile every operation anew)."""
    ref = rsjax.reference_values(rsjax.PAPER, t, M_PAPER, T_PAPER)
    return rsjax.lyapunov(rsjax.State(*(s[:, i] for i in range(5))), ref)


@settings(max_examples=20, deadline=None, derandomize=True)
@given(
    direction=st.lists(st.floats(-1.0, 1.0), min_size=5, max_size=5),
    radius=st.floats(0.1, 3.0),
    k_u=st.floats(0.5, 10.0),
    k_v=st.floats(0.5, 10.0),
)
def test_lyapunov_non_increasing(direction, radius, k_u, k_v):
    d = np.asarray(direction)
    nd = np.linalg.norm(d)
    if nd < 1e-3:
        d, nd = np.ones(5), math.sqrt(5.0)
    x0 = radius * d / nd
    sol = rsjax.simulate(x0, rsjax.params(k_u=k_u, k_v=k_v), tf=V_TF, options=rsjax.Options(store_every=1))
    assert sol.status_names[()] != "failed"
    t, s = sol.times, sol.states
    assert t is not None and s is not None  # store_every=1
    keep = np.isfinite(s).all(axis=-1)
    if sol.converged:
        keep &= t < sol.hitting_time
    V = np.asarray(_lyapunov_along(t, s))[keep]  # every example has the same shapes
    t = t[keep]
    dV = np.diff(V)
    tol = 1e-9 * np.maximum(V[:-1], 1e-300)
    bad = np.flatnonzero(dV > tol)
    assert bad.size == 0, (t[bad[:3]], (dV / V[:-1])[bad[:3]])


# ---- the switch freezes the state --------------------------------------------------------------------


def test_switch_freezes_state(oracle):
    x0 = oracles.switch_x0()  # |x0| = 0.06, hits at about 5.9 s
    sol = rsjax.simulate(x0, tf=V_TF, options=rsjax.Options(store_every=1))
    assert sol.status_names[()] == "converged"
    t_ref = oracle("switch_dop853")  # DOP853 at rtol 1e-10, to oracles.SWITCH_TF = V_TF
    assert abs(float(sol.hitting_time) - t_ref) < 1e-3
    assert np.linalg.norm(sol.final_state) == pytest.approx(EPS, rel=1e-6)
    times, states = sol.times, sol.states
    assert times is not None and states is not None  # store_every=1
    after = times >= sol.hitting_time
    before = ~after
    assert after.sum() > 100 and before.sum() > 100
    np.testing.assert_array_equal(states[after], np.broadcast_to(sol.final_state, (after.sum(), 5)))
    assert np.all(np.linalg.norm(states[before], axis=-1) >= EPS * (1 - 1e-12))
    # the regulator's controls are zero once frozen
    u, v = sol.controls()
    assert np.all(u[after] == 0) and np.all(v[after] == 0)


# ---- batching -------------------------------------------------------------------------------------


def _check_shapes(sol, B):
    assert sol.shape == B
    for name in SOLUTION_ARRAYS:
        a = getattr(sol, name)
        assert a.shape[: len(B)] == B, (name, a.shape, B)
    assert sol.final_state.shape == B + (5,)
    assert sol.initial_state.shape == B + (5,)
    assert sol.period_norms.shape == B + (sol.config["record_periods"],)
    for k, v in sol.params.items():
        assert v.shape == B, (k, v.shape)


# all batched cases below flatten to 6 trajectories: one compilation
BATCH_TF = 20.0


def test_batch_shapes_broadcast():
    rng = np.random.default_rng(3)
    X6 = unit(rng, 6, 0.3)
    cases = [
        (X6, rsjax.params(), (6,)),
        (X6, rsjax.params(k_u=np.linspace(1, 5, 6)), (6,)),
        (X6.reshape(2, 3, 5), rsjax.params(k_v=np.array([2.0, 3.0, 4.0])), (2, 3)),
        (
            X6.reshape(2, 3, 5),
            rsjax.params(k_u=np.array([[1.0], [2.0]]), M=np.array([1.0, 1.5, 2.0])),
            (2, 3),
        ),
        (X6[0], rsjax.params(T=np.linspace(4, 8, 6).reshape(3, 2)), (3, 2)),
    ]
    for x0, p, B in cases:
        sol = rsjax.simulate(x0, p, tf=BATCH_TF)
        _check_shapes(sol, B)
        np.testing.assert_array_equal(sol.initial_state, np.broadcast_to(x0, B + (5,)))
    # the scalar case
    _check_shapes(rsjax.simulate(rsjax.PAPER_X0, tf=BATCH_TF), ())


def test_batch_matches_single_trajectories():
    rng = np.random.default_rng(4)
    X = unit(rng, 2, 0.2)
    ku = np.array([2.0, 3.0, 6.0])
    sol = rsjax.simulate(X, rsjax.params(k_u=ku), tf=BATCH_TF, product=True)
    _check_shapes(sol, (2, 3))
    for i in range(2):
        for j in range(3):
            one = rsjax.simulate(X[i], rsjax.params(k_u=ku[j]), tf=BATCH_TF)
            assert sol.params["k_u"][i, j] == ku[j]
            np.testing.assert_array_equal(sol.initial_state[i, j], X[i])
            assert sol.status[i, j] == one.status
            np.testing.assert_allclose(sol.final_state[i, j], one.final_state, rtol=1e-12, atol=1e-14)
            np.testing.assert_allclose(sol.hitting_time[i, j], one.hitting_time, rtol=1e-12)


def test_product_shapes():
    rng = np.random.default_rng(5)
    X = unit(rng, 1, 0.3)  # B_x = (1,)
    p = rsjax.params(k_u=np.array([1.0, 2.0, 3.0]), M=np.array([[1.0], [2.0]]))  # (2, 3)
    sol = rsjax.simulate(X, p, tf=BATCH_TF, product=True)
    _check_shapes(sol, (1, 2, 3))
    np.testing.assert_array_equal(sol.params["M"][0], [[1.0] * 3, [2.0] * 3])
    np.testing.assert_array_equal(sol.params["k_u"][0], [[1.0, 2.0, 3.0]] * 2)
    # x0 batch (2, 3) and params batch (2,): product gives (2, 3, 2)... flattened 12
    sol = rsjax.simulate(
        unit(rng, 6).reshape(2, 3, 5), rsjax.params(k_v=np.array([2.0, 5.0])), tf=BATCH_TF, product=True
    )
    _check_shapes(sol, (2, 3, 2))
    with pytest.raises(ValueError, match="initial_state"):
        rsjax.simulate(unit(rng, 4), rsjax.params(k_u=np.ones(3)), tf=BATCH_TF)


def test_stored_trajectory_shapes():
    rng = np.random.default_rng(6)
    sol = rsjax.simulate(unit(rng, 1, 0.3)[0], tf=V_TF, options=rsjax.Options(store_every=1))
    assert sol.times is not None and sol.states is not None  # store_every=1
    assert sol.times.ndim == 1 and sol.states.shape == sol.times.shape + (5,)
    assert sol.times[0] == 0.0


# ---- float32 ----------------------------------------------------------------------------------------


def test_float32(paper_sol):
    sol = rsjax.simulate(rsjax.PAPER_X0, options=rsjax.Options(dtype="float32"))
    assert sol.status_names[()] == "converged"
    assert abs(float(sol.hitting_time) - float(paper_sol.hitting_time)) < 0.01


# ---- no recompilation on new parameter values ----------------------------------------------------


def test_no_recompile_on_new_values(paper_sol):
    # warm: the same shapes, and lanes that need the same kernels (a kernel is built the first time
    # some lane needs it: b's lane is stiff enough for the careful kernel)
    rsjax.simulate(rsjax.PAPER_X0, rsjax.params(k_u=3.0), tf=50.0)
    rsjax.simulate(
        (0.1, 0.2, 0.0, -0.5, 0.4), rsjax.params(k_u=5.0, k_v=2.0, M=2.0, T=7.0, eps=0.05), tf=60.0
    )
    before = _engine.compiles()
    with CompileCounter() as cc:
        a = rsjax.simulate(rsjax.PAPER_X0, rsjax.params(k_u=3.7), tf=50.0)
        b = rsjax.simulate(
            (0.1, 0.2, 0.0, -0.5, 0.4), rsjax.params(k_u=5.0, k_v=2.0, M=2.0, T=7.0, eps=0.04), tf=80.0
        )
    assert _engine.compiles() == before
    assert cc.n == 0, f"{cc.n} XLA compilations on a parameter value change"
    assert a.status.shape == b.status.shape == ()


# ---- validation ---------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(params=rsjax.params(k_u=0.0)), "k_u"),
        (dict(params=rsjax.params(k_u=-1.0)), "k_u"),
        (dict(params=rsjax.params(k_v=np.array([1.0, -2.0]))), "k_v"),
        (dict(params=rsjax.params(eps=math.nan)), "eps"),
        (dict(initial_state=(0.0, math.nan, 0.0, -1.0, 1.0)), "initial_state"),
        (dict(initial_state=(0.0, 0.0, 0.0, -1.0)), "initial_state"),
        (dict(initial_state=np.zeros((3, 4))), "initial_state"),
        (dict(initial_state=np.zeros((3, 5)), params=rsjax.params(k_u=np.ones(4))), "initial_state"),
        (dict(params=rsjax.params(k_u=np.ones(2), k_v=np.ones(3))), "params"),
        (dict(dt=1.0), "dt"),
        (dict(dt=T_PAPER / 10), "dt"),
        (dict(dt=0.0), "dt"),
        (dict(tf=0.0), "tf"),
        (dict(tf=-5.0), "tf"),
        (dict(tf=math.inf), "tf"),
    ],
)
def test_bad_input_raises_before_compilation(kwargs, name, monkeypatch):
    def no_engine(*a, **k):
        raise AssertionError("the engine was reached before validation")

    monkeypatch.setattr(_engine, "run", no_engine)
    monkeypatch.setattr(_engine, "kernel", no_engine)
    kwargs = dict(kwargs)
    x0 = kwargs.pop("initial_state", rsjax.PAPER_X0)
    with CompileCounter() as cc, pytest.raises(ValueError, match=rf"^{name}\b"):
        rsjax.simulate(x0, **kwargs)
    assert cc.n == 0


def test_bad_options():
    with pytest.raises(ValueError, match="^method"):
        rsjax.Options(method="rk45")
    with pytest.raises(ValueError, match="^dtype"):
        rsjax.Options(dtype="float16")
    with pytest.raises(ValueError, match="^steps_per_period"):
        rsjax.Options(steps_per_period=7)


# ---- NaN is never a hitting time ----------------------------------------------------------------------


def _check_no_nan_hitting_time(sol):
    d = sol.to_dict()
    json.dumps(d, allow_nan=False)  # to_dict is JSON-ready: no NaN anywhere
    names = sol.status_names.reshape(-1)
    ht = sol.hitting_time.reshape(-1)
    for i, nm in enumerate(names):
        if nm == "converged":
            assert np.isfinite(ht[i]) and d["hitting_time"][i] == ht[i]
        else:
            assert np.isnan(ht[i]), (nm, ht[i])
            assert d["hitting_time"][i] is None
    conv = ht[names == "converged"]
    s = d["summary"]
    assert s["converged"] == conv.size
    if conv.size:
        assert s["hitting_time_max_converged"] == pytest.approx(conv.max())
    # the worst case, as in rsjax sweep: inf (null in JSON) where some lane did not converge
    full = sol.summary()
    if conv.size == ht.size:
        assert full["hitting_time_max"] == s["hitting_time_max"] == pytest.approx(conv.max())
    else:
        assert full["hitting_time_max"] == np.inf and s["hitting_time_max"] is None
    return set(names)


def test_nan_never_a_hitting_time():
    # one batch of 6: converging, non-converging (tiny eps) and, at |x0| = 1e6, a lane far beyond
    # what steps split at the stiffness bound can integrate. Whatever the engine makes of each, a
    # hitting time is reported only for converged lanes.
    rng = np.random.default_rng(8)
    X = np.concatenate(
        [np.array([rsjax.PAPER_X0] * 2), np.array([[1e6, 0.0, 0.0, 0.0, 0.0]]), unit(rng, 3, 0.3)]
    )
    eps = np.array([0.05, 1e-9, 0.05, 0.05, 1e-9, 0.05])
    with np.errstate(over="ignore", invalid="ignore"):
        sol = rsjax.simulate(X, rsjax.params(eps=eps), tf=150.0)
        names = _check_no_nan_hitting_time(sol)
    assert names >= {"converged", "not_converged"}
    assert sol.status_names[0] == "converged" and sol.status_names[1] == "not_converged"
    if sol.status_names[2] == "failed":
        assert sol.to_dict()["hitting_time"][2] is None
    one = rsjax.simulate(rsjax.PAPER_X0, rsjax.params(eps=1e-9), tf=20.0)
    assert one.status_names[()] == "not_converged"
    assert np.isnan(one.hitting_time) and one.to_dict()["hitting_time"] == [None]


def test_k_u_20_and_MT_40_from_radius_10_match_lsoda(oracle):
    """The corner of the stated range the other stiff cases leave out: k_u = 20, M T = 40, |x0| = 10."""
    X, kw = oracles.corner_cases()
    sol = rsjax.simulate(X, rsjax.params(**kw), tf=600.0)
    for i, t_ref in enumerate(oracle("corner_lsoda")):  # LSODA at rtol 1e-10, to 600 s
        assert t_ref is not None and sol.status_names[i] == "converged"
        assert abs(sol.hitting_time[i] - t_ref) < 0.02, (i, sol.hitting_time[i], t_ref)


# ---- export ------------------------------------------------------------------------------------------


def test_to_xarray_writes_netcdf(tmp_path, paper_sol):
    import xarray as xr

    path = tmp_path / "paper.nc"
    paper_sol.to_xarray().to_netcdf(path)
    back = xr.open_dataset(path)
    assert float(back["hitting_time"]) == float(paper_sol.hitting_time)
    assert back.attrs["product"] == "False" and back.attrs["devices"] == "None"
    assert back.attrs["steps_per_period"] == paper_sol.config["steps_per_period"]
    back.close()
