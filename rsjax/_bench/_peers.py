"""Benchmark workers for the tools people would use instead: diffrax, SciPy, Numba and the C
yardstick (rsjax's own rk4.c, built with the system compiler, or an external source), on the
standard case."""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import subprocess
import tempfile
import time

import numpy as np

from .._ics import sample_ics
from ._cases import timed


def _diffrax(case, adaptive: bool):
    import diffrax
    import jax
    import jax.numpy as jnp
    import optimistix as optx

    import rsjax
    from rsjax._laws import closed_loop

    n = case["n"]
    x0 = jnp.asarray(sample_ics(n, 1.0, case["seed"], "sphere"))
    p = rsjax.params(**{k: case[k] for k in ("k_u", "k_v", "M", "T", "eps")})

    def rhs(t, y, args):
        return jnp.stack(list(closed_loop(t, rsjax.State(*y), p, switch=False)))

    def cond(t, y, args, **kw):
        return jnp.sum(y * y) - case["eps"] ** 2

    nsteps = int(round(case["tf"] / case["dt"]))
    if adaptive:
        # diffrax 0.6 takes jump_ts here; 0.7 still does, returning ClipStepSizeController(PIDController)
        ctrl = diffrax.PIDController(
            rtol=1e-8,
            atol=1e-10,
            jump_ts=jnp.arange(0.0, case["tf"] + 1e-9, case["T"] / 2),  # pyright: ignore[reportCallIssue]
        )
        max_steps = 20 * nsteps
    else:
        ctrl = diffrax.ConstantStepSize()
        max_steps = nsteps + 2

    def one(y0):
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(rhs),
            diffrax.Tsit5(),
            0.0,
            case["tf"],
            case["dt"],
            y0,
            stepsize_controller=ctrl,
            saveat=diffrax.SaveAt(t1=True),
            max_steps=max_steps,
            event=diffrax.Event(cond, root_finder=optx.Newton(rtol=1e-10, atol=1e-10)),
            throw=False,
        )
        assert sol.ts is not None  # SaveAt(t1=True)
        return sol.ts[-1], sol.event_mask

    fn = jax.jit(jax.vmap(one))
    t0 = time.perf_counter()
    compiled = fn.lower(x0).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    ts, mask = jax.block_until_ready(compiled(x0))
    seconds = time.perf_counter() - t0
    hit = np.where(np.asarray(mask), np.asarray(ts), np.nan)
    return dict(seconds=seconds, compile_s=compile_s, hits=hit)


def _scipy(case):
    import rsjax

    from .._oracles import scipy_hitting_time

    p = rsjax.params(**{k: case[k] for k in ("k_u", "k_v", "M", "T", "eps")})
    x0 = sample_ics(case["n"], 1.0, case["seed"], "sphere")
    hit = np.full(case["n"], np.nan)
    t0 = time.perf_counter()
    for i in range(case["n"]):
        t_hit, _ = scipy_hitting_time(x0[i], p, tf=case["tf"], method="RK45", rtol=1e-8, atol=1e-10)
        if t_hit is not None:
            hit[i] = t_hit
    return dict(seconds=time.perf_counter() - t0, compile_s=0.0, hits=hit)


def _numba(case):
    """RK4 written in Numba as the C yardstick is: structure of arrays, blocks of lanes over the
    cores (prange), the reference evaluated once per stage for the whole block (every lane shares
    t), a branch-free inner loop over the block's lanes the compiler can vectorise, and the
    fast-math flags the hand-written yardstick is built with (-ffast-math -fno-finite-math-only:
    no assumption that values are finite)."""
    run = _numba_kernels(case)
    X = np.ascontiguousarray(sample_ics(case["n"], 1.0, case["seed"], "sphere").T)
    hit = np.full(case["n"], np.nan)
    t0 = time.perf_counter()
    run(X[:, :2].copy(), hit[:2].copy())
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    run(X, hit)
    return dict(seconds=time.perf_counter() - t0, compile_s=compile_s, hits=hit)


NUMBA_FAST = {"nsz", "arcp", "contract", "afn", "reassoc"}  # -ffast-math -fno-finite-math-only


def _numba_law(case):
    """The Numba peer's reference (5)-(8) at t and closed loop (1) + (13)-(14): (ref, rhs)."""
    import numba  # pyright: ignore[reportMissingImports]  (optional: the bench extra)

    k_u, k_v, M, T = (case[k] for k in ("k_u", "k_v", "M", "T"))
    fast = NUMBA_FAST

    @numba.njit(inline="always", fastmath=fast)
    def ref(t):
        w = 4 * np.pi / T
        ph = t % T
        sn, a = M * np.sin(w * ph), (1 - np.cos(w * ph)) * M / w
        if ph < T / 2:
            return sn, 0.0, a, 0.0
        return 0.0, sn, 0.0, a

    @numba.njit(inline="always", fastmath=fast)
    def rhs(r, s0, s1, s2, s3, s4):
        ur, vr, xr, yr = r
        P = s2 + s0 * s3 + s1 * s4
        u = ur - vr * P - k_u * (s0 - xr)
        v = vr - k_v * (s1 - yr + s0 * P)
        return u, v, s0 * v, s0 * s0 * v, s0 * s1 * v

    return ref, rhs


def _numba_kernels(case):
    """The Numba peer's loop for the case: run(X (5, N), hit (N,)), hit times written in place."""
    import numba  # pyright: ignore[reportMissingImports]  (optional: the bench extra)

    ref, rhs = _numba_law(case)
    eps, dt, nsteps, block = case["eps"], case["dt"], int(round(case["tf"] / case["dt"])), 64

    @numba.njit(fastmath=NUMBA_FAST)
    def run_block(S, hit):
        m = S.shape[1]
        h2, w6 = 0.5 * dt, dt / 6
        for k in range(nsteps):
            t = k * dt
            r0, r1, r2 = ref(t), ref(t + h2), ref(t + dt)
            for j in range(m):
                s0, s1, s2, s3, s4 = S[0, j], S[1, j], S[2, j], S[3, j], S[4, j]
                inside = s0 * s0 + s1 * s1 + s2 * s2 + s3 * s3 + s4 * s4 < eps * eps
                hit[j] = t if inside and hit[j] != hit[j] else hit[j]
                a0, a1, a2, a3, a4 = rhs(r0, s0, s1, s2, s3, s4)
                b0, b1, b2, b3, b4 = rhs(
                    r1, s0 + h2 * a0, s1 + h2 * a1, s2 + h2 * a2, s3 + h2 * a3, s4 + h2 * a4
                )
                c0, c1, c2, c3, c4 = rhs(
                    r1, s0 + h2 * b0, s1 + h2 * b1, s2 + h2 * b2, s3 + h2 * b3, s4 + h2 * b4
                )
                d0, d1, d2, d3, d4 = rhs(
                    r2, s0 + dt * c0, s1 + dt * c1, s2 + dt * c2, s3 + dt * c3, s4 + dt * c4
                )
                # a lane inside the ball is frozen (the yardstick's rule)
                g = 0.0 if hit[j] == hit[j] else w6
                S[0, j] = s0 + g * (a0 + 2 * b0 + 2 * c0 + d0)
                S[1, j] = s1 + g * (a1 + 2 * b1 + 2 * c1 + d1)
                S[2, j] = s2 + g * (a2 + 2 * b2 + 2 * c2 + d2)
                S[3, j] = s3 + g * (a3 + 2 * b3 + 2 * c3 + d3)
                S[4, j] = s4 + g * (a4 + 2 * b4 + 2 * c4 + d4)

    @numba.njit(parallel=True)
    def run(X, hit):
        nb = (X.shape[1] + block - 1) // block
        for b in numba.prange(nb):
            lo, hi = b * block, min(X.shape[1], b * block + block)
            S = X[:, lo:hi].copy()
            hb = hit[lo:hi].copy()
            run_block(S, hb)
            hit[lo:hi] = hb

    return run


OWN_C = pathlib.Path(__file__).with_name("rk4.c")  # rsjax's own C baseline (the c-yardstick row)
# what an external yardstick source (--yardstick PATH) is built with, as its README says
EXTERNAL_FLAGS = ("-O3", "-march=native", "-ffast-math", "-fno-finite-math-only", "-fopenmp")
# rk4.c: the first of these that builds (no OpenMP: one thread, its SIMD loop kept; no -march)
OWN_FLAGS = (("-O3", "-march=native", "-fopenmp"), ("-O3", "-march=native", "-fopenmp-simd"), ("-O3",))


def c_compiler() -> str | None:
    """The system's C compiler: $CC where set, else the first of cc, gcc, clang on PATH; None
    where there is none (the C baseline is then skipped)."""
    cc = os.environ.get("CC", "").split()
    if cc:
        return shutil.which(cc[0])
    return next((found for found in map(shutil.which, ("cc", "gcc", "clang")) if found), None)


def build_c(source: str, flag_sets) -> tuple[str, float]:
    """Compile ``source`` with the system compiler and the first of ``flag_sets`` that builds;
    returns the executable and the seconds the build took. RuntimeError (one line) where no
    compiler is found or none of the flag sets builds."""
    cc = c_compiler()
    if cc is None:
        raise RuntimeError("no C compiler (set CC, or install cc, gcc or clang)")
    exe = os.path.join(tempfile.mkdtemp(prefix="rsjax-yardstick-"), "yardstick")
    t0, last = time.perf_counter(), ""
    for flags in flag_sets:
        cmd = [cc, *flags, source, "-o", exe, "-lm"]
        p = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if p.returncode == 0:
            return exe, time.perf_counter() - t0
        last = (p.stderr.strip().splitlines() or ["no output"])[-1]
    raise RuntimeError(f"{os.path.basename(cc)} could not build {source}: {last}")


def _threads_env() -> dict:
    from .._runtime import usable_cores

    return dict(os.environ, OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", str(usable_cores())))


def _yardstick(case, source=None):
    """The C baseline on the case: rsjax's own rk4.c on the case's initial conditions, or the
    external yardstick at ``source`` (its own initial conditions and command line)."""
    if source:
        return _external_yardstick(case, source)
    from .._params import steps_per_period

    exe, build_s = build_c(str(OWN_C), OWN_FLAGS)
    ics, hitfile = exe + ".ics", exe + ".hits"
    sample_ics(case["n"], 1.0, case["seed"], "sphere").astype(np.float64).tofile(ics)
    h = case["T"] / steps_per_period(case["T"], case["dt"])  # the grid rsjax and jax-plain-rk4 use
    args = [ics, hitfile, str(case["n"]), repr(h), str(round(case["tf"] / h))]
    args += [repr(float(case[k])) for k in ("k_u", "k_v", "M", "T", "eps")]
    out = subprocess.run([exe, *args], check=True, capture_output=True, text=True, env=_threads_env()).stdout
    res = json.loads(out)
    hits = np.fromfile(hitfile, dtype=np.float64)
    return dict(
        seconds=res["seconds"],
        compile_s=build_s,
        hits=np.where(hits < 0, np.nan, hits),
        threads=res["threads"],
        nonfinite=res["nonfinite"],
    )


def _external_yardstick(case, source):
    exe, build_s = build_c(source, (EXTERNAL_FLAGS,))
    hitfile = exe + ".hits"
    out = subprocess.run(
        [exe, str(case["n"]), str(case["dt"]), str(case["tf"]), "1", "1", hitfile],
        check=True,
        capture_output=True,
        text=True,
        env=_threads_env(),
    ).stdout
    res = json.loads(out)
    hits = np.fromfile(hitfile, dtype=np.float64)
    hits = np.where(hits < 0, np.nan, hits)
    return dict(seconds=res["seconds"], compile_s=build_s, hits=hits, own_ics=True)


def _plain_rk4(case):
    """What XLA:CPU itself reaches on this CPU: the simplest jit(vmap(fori_loop)) RK4 of (1) under
    (16)-(17), with the reference tabulated once per period and no checks of any kind (no stiffness
    bound, no dips between grid points, no V check, no early exit), the batch sharded over every
    core. The same work as the C yardstick: every trajectory takes every step, frozen once inside."""
    import jax
    import jax.numpy as jnp
    from jax.sharding import Mesh, NamedSharding
    from jax.sharding import PartitionSpec as P

    import rsjax
    from rsjax._params import steps_per_period

    n_dev = rsjax.use_all_cores()
    n_p = steps_per_period(case["T"], case["dt"])
    h = case["T"] / n_p
    one = _plain_rk4_lane(case, _reference_table(n_p, h, case["M"], case["T"]), h, int(round(case["tf"] / h)))
    mesh = Mesh(np.array(jax.devices()[:n_dev]), ("lanes",))
    x0 = jax.device_put(
        jnp.asarray(sample_ics(case["n"], 1.0, case["seed"], "sphere")), NamedSharding(mesh, P("lanes", None))
    )
    fn = jax.jit(jax.vmap(one))
    t0 = time.perf_counter()
    compiled = fn.lower(x0).compile()
    compile_s = time.perf_counter() - t0
    runs = [timed(lambda: np.asarray(jax.block_until_ready(compiled(x0)))) for _ in range(2)]
    hit = np.asarray(runs[-1][1])
    return dict(
        seconds=min(t for t, _ in runs),
        compile_s=compile_s,
        hits=np.where(hit >= 0, hit, np.nan),
        devices=n_dev,
    )


def _reference_table(n_p: int, h: float, M: float, T: float):
    """(n_p, 3, 4): u_r, v_r, x_r, y_r of the paper's reference at each step's start, middle and end."""
    import jax.numpy as jnp

    from rsjax._reference import PAPER

    j = np.arange(n_p)
    at = [
        np.stack([np.asarray(a) for a in PAPER(jnp.asarray((j + c) * h), M, T)], -1) for c in (0.0, 0.5, 1.0)
    ]
    return jnp.asarray(np.stack(at, 1))


def _plain_rk4_lane(case, table, h: float, nsteps: int):
    """One lane of jax-plain-rk4: RK4 over nsteps steps of h from s0, reading the reference from
    ``table``; returns the first grid time inside the ball (-1: none). Frozen once inside."""
    import jax
    import jax.numpy as jnp

    n_p = table.shape[0]
    ku, kv, eps2 = case["k_u"], case["k_v"], case["eps"] ** 2

    def f(s, r):
        x, y, z1, z2, z3 = s
        bracket = z1 + x * z2 + y * z3
        u = r[0] - r[1] * bracket - ku * (x - r[2])
        v = r[1] - kv * (y - r[3] + x * bracket)
        xv = x * v
        return (u, v, xv, x * xv, y * xv)

    def body(k, carry):
        s, hit = carry
        r = table[k % n_p]
        k1 = f(s, r[0])
        k2 = f(tuple(a + 0.5 * h * b for a, b in zip(s, k1)), r[1])
        k3 = f(tuple(a + 0.5 * h * b for a, b in zip(s, k2)), r[1])
        k4 = f(tuple(a + h * b for a, b in zip(s, k3)), r[2])
        inside = sum(a * a for a in s) < eps2
        hit = jnp.where((hit < 0) & inside, k * h, hit)
        m = jnp.where(hit < 0, h / 6, 0.0)
        return tuple(a + m * (b + 2 * c + 2 * d + e) for a, b, c, d, e in zip(s, k1, k2, k3, k4)), hit

    def one(s0):
        _s, hit = jax.lax.fori_loop(0, nsteps, body, (tuple(s0), jnp.asarray(-1.0)))
        return hit

    return one


def _scipy_dop853_steps(case):
    """SciPy's DOP853 on the paper's initial condition, restarted at each half period (the
    reference's kinks), at a few tolerances: steps, evaluations of the vector field and the hitting
    time's error against LSODA at rtol 1e-12. A peer for the adaptive path's step counts, not for
    its speed (SciPy steps one trajectory in Python)."""
    from scipy.integrate import solve_ivp

    from .._oracles import paper_rhs, scipy_hitting_time
    from .._params import PAPER_X0, params

    p = params(**{k: case[k] for k in ("k_u", "k_v", "M", "T", "eps")})
    t_ref, _ = scipy_hitting_time(PAPER_X0, p, method="LSODA", rtol=1e-12, atol=1e-14)
    eps2 = p.eps * p.eps

    def event(t, y, *a):
        return float(y @ y) - eps2

    event.terminal, event.direction = True, -1
    rows, t0 = [], time.perf_counter()
    for rtol in (1e-6, 1e-8, 1e-10):
        y, t, steps, nfev, hit, k = np.array(PAPER_X0, float), 0.0, 0, 0, None, 0
        while hit is None and t < case["tf"]:
            t1 = min((k + 1) * 0.5 * p.T, case["tf"])
            first = k % 2 == 0
            sol = solve_ivp(
                lambda t_, y_, f=first: paper_rhs(t_, y_, p.k_u, p.k_v, p.M, p.T, f),
                (t, t1), y, method="DOP853", rtol=rtol, atol=rtol * p.eps, events=event,
            )  # fmt: skip
            steps += len(sol.t) - 1
            nfev += sol.nfev
            if sol.status == 1 and len(sol.t_events[0]):
                hit = float(sol.t_events[0][0])
            y, t, k = sol.y[:, -1], t1, k + 1
        err = abs(hit - t_ref) if hit is not None and t_ref is not None else None
        rows.append(dict(rtol=rtol, steps=steps, nfev=nfev, hit_error_s=err))
    return dict(seconds=time.perf_counter() - t0, compile_s=0.0, hits=[t_ref], dop853=rows, own_ics=True)
