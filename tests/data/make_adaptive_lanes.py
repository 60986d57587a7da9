"""Make tests/data/adaptive_lanes.json: near-tangent passes and shallow dips built on purpose, with
dense references, for tests/engine/test_adaptive.py (the near-miss contract of simulate(tol=) and dt).

    .venv/bin/python tests/data/make_adaptive_lanes.py      # a few minutes on two cores

1. The walks. For each of N_ICS initial conditions (the paper's (0, 0, 0, -1, 1) and
   rsjax.sample_ics(N_ICS - 1, 1.0, SEED, "sphere")) at the paper's gains, M and T, the tracking
   closed loop (1) + (13)-(14) with the reference (5)-(8) (rsjax._oracles.paper_rhs, a numpy
   transcription of those equations) is integrated by SciPy's solve_ivp(DOP853, rtol RTOL, atol
   ATOL), one half period [kT/2, (k+1)T/2] at a time (the reference has kinks there), max_step
   FAR_STEP, to WALK_TF. Every local minimum of |x^| is found on the dense output (a sign change
   of d|x^|^2/dt between step ends, refined by a bounded minimisation), with its half period.
   The tracking law needs no eps: under (16)-(17) the loop equals it until the first entry, so the
   first downcrossing of |x^| = eps along this one walk is the hitting time for every eps.
   Also walked: the EXTRA ICs, rsjax.sample_ics(512, 1.0, 7, "sphere")[EXTRA] (the hardest
   "prior" and "entry" lanes of tests/data/near_miss_lanes.json at eps 0.05: ICs whose |x^| has
   its minima near 0.05 late, 90..300 s, where the integration error has accumulated).
2. The lanes. For each walk of the first N_ICS, minima m_k chosen at each T_PICK[j] (the first
   minimum after T_PICK[j] seconds whose earlier minima all lie above (1 + CLEAR) m_k, so the pass
   at m_k is the first to come close); for each EXTRA walk, the minimum nearest EXTRA_EPS with the
   same property. For each margin in MARGINS two lanes: eps = m_k / (1 + margin) ("tangent": the
   pass stays outside by margin; the hit is a later dip) and eps = m_k / (1 - margin) ("dip": it
   enters by margin).
3. The reference of each lane: the half periods of the walk holding a minimum within NEAR (2%)
   of the lane's eps, or its entry, are solved again from the walk's state at their start with
   max_step NEAR_STEP (0.001 s; the dips are 0.004..0.04 s wide, so no dip of |x^| hides between
   steps). t_hit is the first downcrossing of |x^|^2 = eps^2: the first minimum below eps on the
   refined output, and brentq between the last step end above eps before it and the minimum.
   Stored with it: entry_margin (1 - the entering dip's minimum / eps), prior_margin (min over the
   earlier minima / eps - 1) and the time of that closest earlier approach.
A second, independent check of the walks: LSODA (rtol 1e-11) of the same half periods for the
first CHECK_LANES lanes' hitting times; the largest difference is stored (settings.lsoda_check).
"""

from __future__ import annotations

import json
import math
import multiprocessing
import pathlib
import time
from typing import Any

import numpy as np

OUT = pathlib.Path(__file__).resolve().parent / "adaptive_lanes.json"

N_ICS, SEED = 6, 11
EXTRA_SEED, EXTRA_N = 7, 512
EXTRA = (245, 204, 158, 418, 203, 170, 155, 109)
EXTRA_EPS = 0.05
WALK_TF = 400.0
T_PICK = (20.0, 90.0, 170.0, 280.0)  # one chosen minimum after each of these times (s)
CLEAR = 0.01  # the earlier minima above (1 + CLEAR) m_k (consecutive minima differ by 1..3%)
# below the default near_miss_margin (1e-4: must be flagged or right) and above it
MARGINS = (3e-5, 2e-4, 5e-4, 1e-3, 3e-3, 1e-2)
RTOL, ATOL = 1e-12, 1e-14
FAR_STEP = 0.01
NEAR_STEP = 1e-3
NEAR = 0.02
CHECK_LANES = 4


def settings() -> dict:
    return dict(
        n_ics=N_ICS,
        seed=SEED,
        extra_seed=EXTRA_SEED,
        extra_n=EXTRA_N,
        extra=list(EXTRA),
        extra_eps=EXTRA_EPS,
        walk_tf=WALK_TF,
        t_pick=list(T_PICK),
        clear=CLEAR,
        margins=list(MARGINS),
        method="DOP853",
        rtol=RTOL,
        atol=ATOL,
        far_step=FAR_STEP,
        near_step=NEAR_STEP,
        near=NEAR,
        rhs="rsjax._oracles.paper_rhs, half period by half period",
    )


def _solve(y0, t0, t1, p, first, max_step, method="DOP853", rtol=RTOL, atol=ATOL):
    """One half period: (solution, step ends, |x^|^2 there, minima [(t, |x^|, step index)])."""
    from scipy.integrate import solve_ivp
    from scipy.optimize import minimize_scalar

    from rsjax._oracles import paper_rhs

    def rhs(t, y):
        return paper_rhs(t, y, p["k_u"], p["k_v"], p["M"], p["T"], first)

    s = solve_ivp(
        rhs, (t0, t1), y0, method=method, rtol=rtol, atol=atol, max_step=max_step, dense_output=True
    )
    if s.status != 0:
        raise RuntimeError(f"{method} failed at t={s.t[-1]:.6g}: {s.message}")
    ts, ys = s.t, s.y.T
    g = np.einsum("ij,ij->i", ys, ys)
    dg = np.array([2.0 * (y @ rhs(t, y)) for t, y in zip(ts, ys)])

    def n2(t):
        y = s.sol(t)
        return float(y @ y)

    mins = []
    for i in np.flatnonzero((dg[:-1] < 0) & (dg[1:] >= 0)):
        r: Any = minimize_scalar(n2, bounds=(ts[i], ts[i + 1]), method="bounded", options=dict(xatol=1e-13))
        mins.append((float(r.x), math.sqrt(r.fun), int(i)))
    return s, ts, g, mins


def walk(x0, p: dict, tf: float = WALK_TF) -> dict:
    """The coarse walk of one IC: the state at each half period's start and every minimum."""
    half = 0.5 * p["T"]
    y = np.asarray(x0, np.float64)
    starts, minima = [], []  # minima: (t, |x^|, half period)
    k = 0
    while k * half < tf - 1e-12:
        starts.append([float(v) for v in y])
        s, ts, g, mins = _solve(y, k * half, min((k + 1) * half, tf), p, k % 2 == 0, FAR_STEP)
        minima += [(tm, m, k) for tm, m, _ in mins]
        y = s.y[:, -1]
        k += 1
    return dict(starts=starts, minima=minima)


def reference(w: dict, p: dict, eps: float, method="DOP853", rtol=RTOL, atol=ATOL) -> dict:
    """The dense reference of one lane (eps) on its walk (see the module's docstring)."""
    from scipy.optimize import brentq

    half = 0.5 * p["T"]
    e2 = eps * eps
    by_half: dict = {}
    for tm, m, k in w["minima"]:
        by_half.setdefault(k, []).append((tm, m))
    n_half = len(w["starts"])
    near = {k for k, ms in by_half.items() if any(m < eps * (1 + NEAR) for _, m in ms)}
    # the minima lie just after the half periods' starts: a dip may begin in the one before
    near |= {k - 1 for k in near if k > 0}
    t_hit = dip = None
    prior = []  # (t, |x^|) of the minima before the entry
    refined = []
    for k in range(n_half):
        if k not in near:
            if t_hit is None:
                prior += by_half.get(k, [])
                continue
            raise RuntimeError(f"the entering dip at {t_hit} ends in a half period not refined")
        refined.append(k)
        t0, t1 = k * half, min((k + 1) * half, WALK_TF)
        s, ts, g, fm = _solve(
            np.asarray(w["starts"][k]), t0, t1, p, k % 2 == 0, NEAR_STEP, method, rtol, atol
        )

        def gf(t, _s=s):
            v = _s.sol(t)
            return float(v @ v) - e2

        if t_hit is None:
            cand = []
            down = np.flatnonzero((g[:-1] > e2) & (g[1:] <= e2))
            if down.size:  # a downcrossing seen at the step ends
                j = int(down[0])
                cand.append(brentq(gf, ts[j], ts[j + 1], xtol=1e-14, rtol=4 * np.finfo(float).eps))
            for tmf, mf, i in fm:  # a dip that starts and ends inside one step
                if mf < eps:
                    if g[i] > e2:
                        cand.append(brentq(gf, ts[i], tmf, xtol=1e-14, rtol=4 * np.finfo(float).eps))
                    break
            if cand:
                t_hit = float(min(cand))
            prior += [(tmf, mf) for tmf, mf, _ in fm if t_hit is None or tmf < t_hit]
        if t_hit is not None:
            after = [(tmf, mf) for tmf, mf, _ in fm if tmf > t_hit]
            if after:
                dip = after[0]
                if dip[1] >= eps:
                    raise RuntimeError(f"the first minimum after the entry at {t_hit} is outside")
                break
    closest = min(prior, key=lambda a: a[1]) if prior else None
    return dict(
        t_hit=t_hit,
        dip=None if dip is None else [float(dip[0]), float(dip[1])],
        entry_margin=None if dip is None else float(1.0 - dip[1] / eps),
        prior_margin=None if closest is None else float(closest[1] / eps - 1.0),
        prior_t=None if closest is None else float(closest[0]),
        refined_half_periods=refined,
    )


def _clear(mins, j) -> bool:
    return all(mm > mins[j][1] * (1 + CLEAR) for _, mm, _ in mins[:j])


def pick(w: dict, t_after: float) -> int:
    """The first minimum after t_after whose earlier minima all lie above (1 + CLEAR) times it."""
    mins = w["minima"]
    for j, (tm, _, _) in enumerate(mins):
        if tm > t_after and _clear(mins, j):
            return j
    raise RuntimeError(f"no clear minimum after {t_after} s")


def pick_near(w: dict, level: float) -> int:
    """The minimum nearest ``level`` whose earlier minima all lie above (1 + CLEAR) times it."""
    mins = w["minima"]
    ok = [j for j in range(len(mins)) if _clear(mins, j) and mins[j][0] < WALK_TF - 30.0]
    return min(ok, key=lambda j: abs(mins[j][1] - level))


def _walk_job(args):
    x0, p = args
    t = time.time()
    w = walk(x0, p)
    print(f"walk of {np.round(x0, 3)}: {len(w['minima'])} minima, {time.time() - t:.0f} s", flush=True)
    return w


def _lane_job(args):
    w, p, eps = args
    return reference(w, p, eps)


def main():
    import rsjax

    p = {k: float(v) for k, v in rsjax.params()._asdict().items()}
    x0 = np.vstack(
        [
            np.asarray(rsjax.PAPER_X0, np.float64)[None],
            rsjax.sample_ics(N_ICS - 1, 1.0, SEED, "sphere"),
            rsjax.sample_ics(EXTRA_N, 1.0, EXTRA_SEED, "sphere")[list(EXTRA)],
        ]
    )
    t = time.time()
    with multiprocessing.Pool(2) as pool:
        walks = pool.map(_walk_job, [(x, p) for x in x0])
        specs = []
        for i, w in enumerate(walks):
            for k in [pick(w, t) for t in T_PICK] if i < N_ICS else [pick_near(w, EXTRA_EPS)]:
                tm, m, _ = w["minima"][k]
                for margin in MARGINS:
                    specs.append((i, k, tm, m, "tangent", margin, m / (1 + margin)))
                    specs.append((i, k, tm, m, "dip", margin, m / (1 - margin)))
        refs = pool.map(_lane_job, [(walks[s[0]], p, s[6]) for s in specs])
    lanes = []
    for (i, k, tm, m, kind, margin, eps), r in zip(specs, refs):
        lanes.append(
            dict(
                ic=i,
                x0=[float(v) for v in x0[i]],
                kind=kind,
                margin=margin,
                minimum=k,
                t_min=tm,
                m=m,
                eps=eps,
                ref=r,
            )
        )
        print(
            f"ic {i} min {k} ({tm:.2f} s) {kind:7s} {margin:.0e}: t_hit {r['t_hit']} "
            f"entry {r['entry_margin']} prior {r['prior_margin']}"
        )
    # an independent check: LSODA on the same walks' half periods for a few lanes
    worst = 0.0
    for d in lanes[:CHECK_LANES]:
        r = reference(walks[d["ic"]], p, d["eps"], "LSODA", 1e-11, 1e-13)
        worst = max(worst, abs(r["t_hit"] - d["ref"]["t_hit"]))
    st = settings()
    st["lsoda_check"] = dict(lanes=CHECK_LANES, max_t_hit_diff=worst)
    data = dict(settings=st, params=p, lanes=lanes)
    OUT.write_text(json.dumps(data, indent=1, allow_nan=False) + "\n")
    print(f"wrote {len(lanes)} lanes to {OUT} in {time.time() - t:.0f} s (LSODA check {worst:.2e} s)")


if __name__ == "__main__":
    main()
