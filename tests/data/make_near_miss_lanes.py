"""Make tests/data/near_miss_lanes.json: the lanes of tests/engine/test_near_miss.py and their dense
references.

    .venv/bin/python tests/data/make_near_miss_lanes.py      # a few minutes on two cores

1. The lanes. N_ICS = 512 initial conditions rsjax.sample_ics(512, 1.0, SEED, "sphere") at the
   paper's point (rsjax.params(): eps = 0.05, T = 6), run by rsjax.simulate at dt = FINE_DT
   (0.001 s, 6000 steps per period, RK4's error in |x^| ~1e-10 eps) to 600 s. Of the lanes that
   converge before CAP (300 s), those whose first entry is a shallow dip (entry_margin < SHALLOW =
   0.005) and those with an earlier approach that came within SHALLOW of eps (prior_margin <
   SHALLOW) are the hard ones: a small integration error moves their hitting time by about T/2.
   N_KIND of each kind are kept, evenly spread over the sorted margins (the shallowest included),
   and N_RANDOM lanes drawn at random from all 512 (any hitting time, none, or past CAP). The
   engine only chooses which lanes; nothing of it is stored as a reference.
2. The reference of each kept lane, independent of the engine: SciPy's solve_ivp(LSODA, rtol 1e-11,
   atol 1e-13) of the tracking closed loop (1) + (13)-(14) with the paper's reference (5)-(8)
   (rsjax._oracles.paper_rhs, a numpy transcription of the paper's equations), one half
   period [kT/2, (k+1)T/2] at a time (the reference (5)-(8) has kinks there), to 600 s or to the
   end of the entering dip. max_step = FAR_STEP (0.01 s) everywhere and NEAR_STEP (0.001 s) on every
   half period that comes within NEAR (2%) of eps: |x^| has one minimum per ~T/2 and the dips are
   0.004..0.04 s wide, so no two extrema share a step. The hitting time is the first downcrossing
   of |x^|^2 = eps^2, from solve_ivp's event AND from the dense output: every local minimum of
   |x^|^2 (a sign change of d|x^|^2/dt between step ends, refined on the dense output) that lies
   below eps counts as an entry, located by brentq between the step start and the minimum, so a
   dip inside one step is not missed. Also recorded: the entering dip's minimum (entry_margin =
   1 - min|x^| / eps over it) and the closest earlier approach (prior_margin = min over the earlier
   local minima of |x^| / eps - 1, inf where there was none; stored as null).

rsjax._oracles.scipy_hitting_time is not used: it has no max_step and looks for the event
only at LSODA's step ends, so a dip between two of its steps is missed.
"""

from __future__ import annotations

import json
import math
import pathlib
import sys
import time
from typing import Any, cast

import numpy as np

OUT = pathlib.Path(__file__).resolve().parent / "near_miss_lanes.json"

N_ICS, RADIUS, SEED = 512, 1.0, 7
TF = 600.0
FINE_DT = 0.001
CAP = 300.0  # the hard lanes: fine hitting time before this
SHALLOW = 5e-3  # entry_margin / prior_margin below this: a hard lane
N_KIND = 16  # hard lanes of each kind
N_RANDOM = 8
RANDOM_SEED = 2027

RTOL, ATOL = 1e-11, 1e-13
FAR_STEP = 0.01
NEAR_STEP = 1e-3
NEAR = 0.02


def settings() -> dict:
    return dict(
        n_ics=N_ICS,
        radius=RADIUS,
        seed=SEED,
        kind="sphere",
        tf=TF,
        fine_dt=FINE_DT,
        cap=CAP,
        shallow=SHALLOW,
        n_kind=N_KIND,
        n_random=N_RANDOM,
        random_seed=RANDOM_SEED,
        method="LSODA",
        rtol=RTOL,
        atol=ATOL,
        far_step=FAR_STEP,
        near_step=NEAR_STEP,
        near=NEAR,
        rhs="rsjax._oracles.paper_rhs, half period by half period",
    )


# ---- the reference -------------------------------------------------------------------------------


def _half_period(y0, t0, t1, p, first, max_step):
    from scipy.integrate import solve_ivp
    from scipy.optimize import minimize_scalar

    from rsjax._oracles import paper_rhs

    eps2 = p["eps"] ** 2

    def rhs(t, y):
        return paper_rhs(t, y, p["k_u"], p["k_v"], p["M"], p["T"], first)

    def event(t, y):
        return float(y @ y) - eps2

    event.direction = -1
    s = solve_ivp(
        rhs,
        (t0, t1),
        y0,
        method="LSODA",
        rtol=RTOL,
        atol=ATOL,
        max_step=max_step,
        dense_output=True,
        events=event,
    )
    if s.status != 0:
        raise RuntimeError(f"LSODA failed at t={s.t[-1]:.6g}: {s.message}")
    ts, ys = s.t, s.y.T
    g = np.einsum("ij,ij->i", ys, ys) - eps2
    dg = np.array([2.0 * (y @ rhs(t, y)) for t, y in zip(ts, ys)])

    def n2(t):
        y = s.sol(t)
        return float(y @ y)

    mins = []  # (t, |x^|, index of the step end before it)
    for i in np.flatnonzero((dg[:-1] < 0) & (dg[1:] >= 0)):
        r: Any = minimize_scalar(n2, bounds=(ts[i], ts[i + 1]), method="bounded", options=dict(xatol=1e-13))
        mins.append((float(r.x), math.sqrt(r.fun), int(i)))
    return s, ts, g, mins


def reference(x0, p: dict | None = None, tf: float = TF) -> dict:
    """The dense reference of one lane (see the module's docstring): t_hit (None: not by tf), the
    entering dip (t, |x^|), entry_margin, prior_margin, the earlier approach's time, t_exit and
    the solver's work."""
    from scipy.optimize import brentq

    if p is None:
        import rsjax

        p = {k: float(v) for k, v in rsjax.params()._asdict().items()}
    eps = p["eps"]
    y = np.asarray(x0, dtype=np.float64)
    half = 0.5 * p["T"]
    t_hit = dip = t_exit = None
    prior = []  # (t, |x^|) of the local minima before the entry
    steps = 0
    k = 0
    while k * half < tf - 1e-12:
        t0, t1 = k * half, min((k + 1) * half, tf)
        first = k % 2 == 0
        s, ts, g, mins = _half_period(y, t0, t1, p, first, FAR_STEP)
        lowest = min([m for _, m, _ in mins] + [math.sqrt(max(v + eps * eps, 0.0)) for v in g])
        if lowest < eps * (1.0 + NEAR):
            s, ts, g, mins = _half_period(y, t0, t1, p, first, NEAR_STEP)
        steps += len(ts) - 1

        def gf(t, _s=s):
            v = _s.sol(t)
            return float(v @ v) - eps * eps

        if t_hit is None:
            cand = []
            # downcrossings at the step ends, refined on the dense output ...
            for j in np.flatnonzero((g[:-1] > 0) & (g[1:] <= 0))[:1]:
                cand.append(brentq(gf, ts[j], ts[j + 1], xtol=1e-14))
            # ... solve_ivp's own event ...
            ev = list(s.t_events[0][:1])
            # ... and a dip that starts and ends inside one step (both step ends outside)
            for tm, m, j in mins:
                if m < eps:
                    if g[j] > 0:
                        cand.append(brentq(gf, ts[j], tm, xtol=1e-14))
                    break
            if cand or ev:
                if cand and ev and abs(min(cand) - ev[0]) > 1e-8:
                    raise RuntimeError(f"event {ev[0]!r} and dense output {min(cand)!r} disagree")
                t_hit = float(min(cand + ev))
            prior += [(tm, m) for tm, m, _ in mins if t_hit is None or tm < t_hit]
        if t_hit is not None and dip is None:
            after = [(tm, m) for tm, m, _ in mins if tm > t_hit]
            if after:
                dip = after[0]
        if dip is not None and t_exit is None:
            up = [j for j in np.flatnonzero(ts > dip[0]) if g[j] > 0]
            if up:  # (the dip's minimum may lie in the previous half period)
                t_exit = float(cast(float, brentq(gf, max(dip[0], t0), ts[up[0]], xtol=1e-14)))
        y = s.y[:, -1]
        k += 1
        if t_exit is not None:
            break
    closest = min(prior, key=lambda tm: tm[1]) if prior else None
    return dict(
        t_hit=t_hit,
        converged=t_hit is not None,
        dip=None if dip is None else [float(dip[0]), float(dip[1])],
        t_exit=t_exit,
        entry_margin=None if dip is None else float(1.0 - dip[1] / eps),
        prior_margin=math.inf if closest is None else float(closest[1] / eps - 1.0),
        prior_t=None if closest is None else float(closest[0]),
        n_minima=len(prior),
        lsoda_steps=steps,
        t_end=float(min(k * half, tf)),
    )


# ---- the lanes -----------------------------------------------------------------------------------


def spread(lanes, key, n):
    """n of the lanes, evenly spread over their sorted key (the smallest included)."""
    lanes = sorted(lanes, key=key)
    if len(lanes) <= n:
        return lanes
    return [lanes[int(round(j))] for j in np.linspace(0, len(lanes) - 1, n)]


def select(fine) -> dict:
    """lane -> kind ("entry", "prior", "random")."""
    h, em, pm = fine.hitting_time, fine.entry_margin, fine.prior_margin
    ok = fine.converged & (h < CAP)
    entry = [int(i) for i in np.flatnonzero(ok & (em < SHALLOW))]
    prior = [int(i) for i in np.flatnonzero(ok & (pm < SHALLOW) & ~(em < SHALLOW))]
    kinds = {i: "entry" for i in spread(entry, lambda i: em[i], N_KIND)}
    kinds.update({i: "prior" for i in spread(prior, lambda i: pm[i], N_KIND)})
    rest = np.array([i for i in range(N_ICS) if i not in kinds])
    for i in np.random.default_rng(RANDOM_SEED).choice(rest, N_RANDOM, replace=False):
        kinds[int(i)] = "random"
    print(
        f"hard candidates: {len(entry)} entry, {len(prior)} prior (of {int(ok.sum())} lanes "
        f"converging before {CAP} s)",
        flush=True,
    )
    return dict(sorted(kinds.items()))


def _f(v):
    v = float(v)
    return None if math.isnan(v) else v


def plain(v):
    """JSON without NaN or inf: both are written null (a prior_margin of null is +inf: no earlier
    approach, or for the fine run none within the engine's window of 2.5%)."""
    if isinstance(v, dict):
        return {k: plain(x) for k, x in v.items()}
    if isinstance(v, list):
        return [plain(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def main():
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))  # tests/
    import rsjax

    rsjax.use_all_cores(2)
    p = rsjax.params()
    x0 = rsjax.sample_ics(N_ICS, RADIUS, SEED, "sphere")
    t = time.time()
    fine = rsjax.simulate(x0, p, tf=TF, dt=FINE_DT, options=rsjax.Options(records=False))
    print(f"fine run ({N_ICS} lanes, dt {FINE_DT}): {time.time() - t:.0f} s", flush=True)
    kinds = select(fine)
    pd = {k: float(v) for k, v in p._asdict().items()}
    lanes = []
    for i, kind in kinds.items():
        t = time.time()
        r = reference(x0[i], pd, TF)
        lanes.append(
            dict(
                ic_index=i,
                kind=kind,
                x0=[float(v) for v in x0[i]],
                ref=r,
                fine=dict(
                    t_hit=_f(fine.hitting_time[i]),
                    status=str(fine.status_names[i]),
                    entry_margin=_f(fine.entry_margin[i]),
                    prior_margin=_f(fine.prior_margin[i]),
                ),
            )
        )
        print(
            f"lane {i:3d} {kind:6s}: ref t={r['t_hit']} fine t={fine.hitting_time[i]:.6f} "
            f"entry {r['entry_margin']} (fine {fine.entry_margin[i]:.3e}) prior {r['prior_margin']:.3e} "
            f"(fine {fine.prior_margin[i]:.3e})  {time.time() - t:.1f} s",
            flush=True,
        )
    data = dict(settings=settings(), params=pd, lanes=lanes)
    OUT.write_text(json.dumps(plain(data), indent=1, allow_nan=False) + "\n")
    print(f"wrote {len(lanes)} lanes to {OUT}")


if __name__ == "__main__":
    main()
