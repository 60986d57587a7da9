"""The differentiable metrics: values against the engine, gradients against central differences and
against the other autodiff mode, the implicit-function derivative of tau against the issue's
reference values (finite differences of a tight SciPy solve), and the surrogate's continuity."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import PAPER_RHO

import rsjax
from rsjax._metrics import metric, reduce, split_name
from rsjax._params import Params

X0 = jnp.asarray(rsjax.PAPER_X0)
THETA = ("k_u", "k_v", "M", "T")
# per-trajectory metrics at once, so one compile serves every check below
NAMES = ("hitting_time", "settling_surrogate", "cost", "effort", "peak_control")


@pytest.fixture(autouse=True, scope="module")
def _float64():
    """The metrics are pure JAX: they run at the precision of their caller, here float64."""
    with jax.enable_x64(True):
        yield


# every point runs on the grid built at T = 6 (600 steps per period, 30 periods): one compile
# serves all three, vmapped; at T = 4 that is h = 0.0067 and a 120 s horizon
GRID_T, TF, DT = 6.0, 180.0, 0.01
F = metric(NAMES, T=GRID_T, tf=TF, dt=DT)


def _g(theta, x0):
    return F(Params(theta[0], theta[1], theta[2], theta[3], 0.05), x0)


# points inside smooth pieces of tau, each with its own initial condition
POINTS = [
    ((3.0, 4.0, 1.5, 6.0), rsjax.PAPER_X0),
    ((2.5, 3.0, 2.0, 5.0), (0.3, -0.5, 0.2, 0.6, -0.4)),
    ((3.0, 1.0, 3.0, 4.0), (0.4, -0.3, -0.6, 0.2, 0.5)),
]


@pytest.fixture(scope="module")
def derivatives():
    th = jnp.asarray([p for p, _ in POINTS], dtype=float)
    x0 = jnp.asarray([x for _, x in POINTS], dtype=float)
    val = np.asarray(jax.jit(jax.vmap(_g))(th, x0))
    rev = np.asarray(jax.jit(jax.vmap(jax.jacrev(_g)))(th, x0))
    fwd = np.asarray(jax.jit(jax.vmap(jax.jacfwd(_g)))(th, x0))
    # central differences at two steps: where they disagree, the point is not inside a smooth piece
    # (or the differences are round-off), and the comparison would mean nothing
    fds = []
    f8 = jax.jit(jax.vmap(jax.vmap(_g, in_axes=(0, None))))  # built once: one compile for both
    for rel in (1e-5, 5e-6):
        steps = rel * np.maximum(np.abs(np.asarray(th)), 1.0)  # (P, 4)
        shifts = np.concatenate([np.eye(4)[None] * steps[:, None], -np.eye(4)[None] * steps[:, None]], 1)
        pts = np.asarray(th)[:, None, :] + shifts  # (P, 8, 4)
        vals = np.asarray(f8(jnp.asarray(pts), x0))  # (P, 8, 5)
        fds.append(np.transpose((vals[:, :4] - vals[:, 4:]) / (2 * steps[:, :, None]), (0, 2, 1)))
    return [(val[i], rev[i], fwd[i], fds[0][i], fds[1][i]) for i in range(len(POINTS))]


def _central(fv, theta, rel, halved=True):
    """Central differences at theta, at relative steps rel and (if halved) rel / 2, of the function
    whose vmapped, jitted form is fv (built once by the caller: one compile for every call)."""
    out = []
    for r in (rel, rel / 2) if halved else (rel,):
        steps = r * np.maximum(np.abs(theta), 1.0)
        shifts = np.concatenate([np.diag(steps), -np.diag(steps)])
        vals = np.asarray(fv(jnp.asarray(theta[None] + shifts)))
        out.append(((vals[:4] - vals[4:]) / (2 * steps[:, None])).T)
    return out


def test_metric_values_are_finite_and_hitting_time_matches_the_engine(derivatives):
    for (theta, x0), (val, *_rest) in zip(POINTS, derivatives):
        assert np.all(np.isfinite(val)), val
        # the engine on the same grid (dt = T / 600), by its own code path: same interpolant
        sol = rsjax.simulate(np.asarray(x0), Params(*theta, 0.05), tf=TF, dt=theta[3] / 600)
        assert abs(val[0] - sol.hitting_time) < 1e-8
        assert abs(val[4] - sol.peak_control) < 1e-12


def test_gradients_match_central_differences(derivatives):
    for (theta, _), (val, rev, _fwd, fd, fd2) in zip(POINTS, derivatives):
        # the two step sizes agree: the differences are trustworthy at this point
        assert np.allclose(fd, fd2, rtol=1e-5, atol=1e-9), (theta, fd, fd2)
        rel = np.abs(rev - fd) / np.maximum(np.abs(fd), 1e-8 * np.abs(val)[:, None] + 1e-300)
        assert rel.max() <= 1e-4, (theta, rel)


def test_forward_and_reverse_mode_agree(derivatives):
    for (_, _), (_val, rev, fwd, _fd, _fd2) in zip(POINTS, derivatives):
        assert np.allclose(rev, fwd, rtol=1e-9, atol=1e-12)


def test_implicit_function_derivative_of_tau_matches_the_reference_values(derivatives):
    # the values, by finite differences of a tight SciPy solve at the paper's point
    ref = {"M": -4.33, "T": 21.75, "k_u": -0.0746, "k_v": -0.169}
    rev = derivatives[0][1][0]
    for i, k in enumerate(THETA):
        assert rev[i] == pytest.approx(ref[k], rel=5e-3), k


def test_spectral_radius_gradient_matches_differences_and_the_other_mode():
    f = metric(("spectral_radius", "efold_time"), T=6.0, tf=1.0, dt=0.01, floquet_steps=512)

    def g(t):
        return f(Params(t[0], t[1], t[2], t[3], 0.05))

    th = np.asarray([(3.0, 4.0, 1.5, 6.0), (2.0, 2.5, 1.2, 5.0)])
    rev = np.asarray(jax.jit(jax.vmap(jax.jacrev(g)))(jnp.asarray(th)))
    fwd = np.asarray(jax.jit(jax.vmap(jax.jacfwd(g)))(jnp.asarray(th)))
    gv = jax.jit(jax.vmap(g))
    fd = np.stack([_central(gv, t, 1e-5, halved=False)[0] for t in th])
    assert np.allclose(rev, fwd, rtol=1e-9)
    assert np.max(np.abs(rev - fd) / np.abs(fd)) <= 1e-4
    # the fixed-step radius is the adaptive rsjax.floquet's at the paper's point (evaluated by the
    # same compiled function as the differences, on a batch of the same shape)
    assert float(gv(jnp.tile(jnp.asarray(th[0]), (8, 1)))[0, 0]) == pytest.approx(PAPER_RHO, abs=5e-6)


def test_batch_reductions_differentiate_like_their_members():
    rng = np.random.default_rng(5)
    x = rng.normal(size=(3, 5))
    x = jnp.asarray(0.8 * x / np.linalg.norm(x, axis=1, keepdims=True))
    f = metric(
        ("mean_cost", "max_peak_control", "softmax_settling_surrogate"),
        T=6.0,
        tf=120.0,
        dt=0.01,
        temperature=2.0,
        extrapolate=True,
    )

    def g(t):
        return f(Params(t[0], t[1], t[2], t[3], 0.05), x)

    th = np.asarray([2.5, 3.0, 2.0, 5.0])
    rev = np.asarray(jax.jit(jax.jacrev(g))(jnp.asarray(th)))
    fwd = np.asarray(jax.jit(jax.jacfwd(g))(jnp.asarray(th)))
    fd, fd2 = _central(jax.jit(jax.vmap(g)), th, 1e-5)
    assert np.allclose(fd, fd2, rtol=1e-5, atol=1e-9)
    assert np.allclose(rev, fwd, rtol=1e-9, atol=1e-12)
    assert np.max(np.abs(rev - fd) / np.maximum(np.abs(fd), 1e-9)) <= 1e-4


def test_surrogate_is_continuous_where_tau_jumps():
    # along M, tau falls in steps: smooth pieces (slope about -4 s per unit M) joined by jumps of
    # about a half-period, where the entry moves to an earlier pass near the eps-sphere
    f = metric(("hitting_time", "settling_surrogate"), T=6.0, tf=300.0, dt=0.01)
    ev = jax.jit(jax.vmap(lambda m: f(rsjax.params(M=m), X0)))
    ms = np.linspace(1.40, 1.60, 41)
    tau, sur = np.asarray(ev(jnp.asarray(ms))).T
    assert np.max(np.abs(sur - tau)) < 6.0  # within a period of tau here (README: measured distance)
    # zoom in on one jump of tau, 40x per round: it stays a jump, the surrogate closes up
    i = int(np.flatnonzero(np.abs(np.diff(tau)) > 6.0 / 4)[0])
    lo, hi = ms[i], ms[i + 1]
    for _ in range(4):
        ms = np.linspace(lo, hi, 41)
        tau, sur = np.asarray(ev(jnp.asarray(ms))).T
        i = int(np.argmax(np.abs(np.diff(tau))))
        lo, hi = ms[i], ms[i + 1]
    assert hi - lo < 1e-8
    assert abs(tau[i + 1] - tau[i]) > 6.0 / 4
    assert abs(sur[i + 1] - sur[i]) < 1e-4


def test_metrics_are_nan_when_not_converged_or_too_stiff():
    # jitted: one compile per metric (evaluated eagerly, every operation compiles on its own)
    short = jax.jit(metric(("hitting_time", "settling_surrogate"), T=6.0, tf=30.0, dt=0.01))
    batch = jax.jit(
        metric(("mean_hitting_time", "max_hitting_time", "softmax_hitting_time"), T=6.0, tf=30.0, dt=0.01)
    )
    ext = jax.jit(metric("settling_surrogate", T=6.0, tf=30.0, dt=0.01, extrapolate=True))
    # the paper's trajectory needs 138 s: not converged in 30 s, so no number; a NaN member (the
    # second trajectory starts inside the ball and converges at once) makes every reduction NaN
    assert np.isnan(np.asarray(short(rsjax.params(), X0))).all()
    assert np.isnan(np.asarray(batch(rsjax.params(), jnp.stack([X0, 0.01 * X0])))).all()
    assert 100.0 < float(ext(rsjax.params(), X0)) < 200.0
    # k_v = 20 with M T = 40 needs far finer steps than dt = 0.1: refused, not returned
    stiff = jax.jit(metric("cost", T=10.0, tf=20.0, dt=0.1))
    assert np.isnan(float(stiff(rsjax.params(k_v=20.0, M=4.0, T=10.0), X0)))


def test_reductions():
    v = jnp.asarray([1.0, 5.0, 3.0])
    assert float(reduce(v, "mean")) == pytest.approx(3.0)
    assert float(reduce(v, "max")) == 5.0
    sm = float(reduce(v, "softmax", 0.5))
    assert 5.0 <= sm <= 5.0 + 0.5 * np.log(3)
    with pytest.raises(ValueError, match="reduction"):
        reduce(v, "median")
    assert split_name("max_hitting_time") == ("hitting_time", "max")
    assert split_name("cost") == ("cost", None)
    with pytest.raises(ValueError, match="metric"):
        split_name("max_speed")


def test_batched_metric_equals_the_per_trajectory_one():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(4, 5))
    x = 0.5 * x / np.linalg.norm(x, axis=1, keepdims=True)
    one = jax.jit(metric("cost", T=6.0, tf=60.0, dt=0.01))  # one compile for the 4 calls
    mean = jax.jit(metric("mean_cost", T=6.0, tf=60.0, dt=0.01))
    p = rsjax.params()
    singles = [float(one(p, jnp.asarray(xi))) for xi in x]
    assert float(mean(p, jnp.asarray(x))) == pytest.approx(np.mean(singles), rel=1e-12)


@pytest.mark.slow
def test_reverse_mode_through_60000_steps_for_256_ics_fits_in_2_gb():
    import subprocess
    import sys
    import textwrap

    code = textwrap.dedent("""
        import resource, jax, jax.numpy as jnp, numpy as np, rsjax
        x = rsjax.sample_ics(256, 1.0, 0, "sphere")
        f = rsjax.metric("mean_cost", T=6.0, tf=600.0, dt=0.01)   # 100 periods x 600 steps
        v, g = jax.jit(jax.value_and_grad(f))(rsjax.params(), jnp.asarray(x))
        assert np.isfinite(float(v)) and all(np.isfinite(float(a)) for a in g[:4])
        print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    peak_mb = float(out.stdout.strip().splitlines()[-1])
    print(f"peak resident memory: {peak_mb:.0f} MB")  # the README's figure (pytest -s shows it)
    assert peak_mb < 2048
