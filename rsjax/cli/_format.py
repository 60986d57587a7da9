"""Text output, one formatter per subcommand: each takes the result (or its to_dict()) and returns
the lines to print. Times are printed to 0.1 ms, rates to 6 digits: what the integration resolves."""

from __future__ import annotations

import numpy as np


def _t(v, nd=4):
    return "-" if v is None else f"{v:.{nd}f} s"


def _state(x):
    return "(" + ", ".join(f"{v:.6g}" for v in x) + ")"


def paper(res) -> list:
    out = [f"hitting time: {res['hitting_time']:.6f} s ({res['status']})",
           "final state:  (" + ", ".join(f"{v:.6f}" for v in res["final_state"]) + ")",
           f"|final state| = {res['final_norm']:.6f}, peak |u| = {res['peak_u']:.4f}, "
           f"peak |v| = {res['peak_v']:.4f}"]
    return out + [f"figure: {p}" for p in res["figures"]]


def simulate(d) -> list:
    s, c = d["summary"], d["config"]
    out = [f"{s['count']} trajectories: {s['converged']} converged, {s['not_converged']} not "
           f"converged, {s['failed']} failed; {s['near_miss']} near misses (margin "
           f"{c['near_miss_margin']:g})"]
    if c.get("tol") is not None:
        out.append(f"step for tol {c['tol']:g} s: dt {c['dt']:g} s (smallest {c['dt_min']:g} s); "
                   f"{c['tol_halvings']} trajectories needed a finer step, {c['tol_unverified']} "
                   f"could not be verified (flagged near miss)")
    if s["hitting_time_max_converged"] is not None:
        worst = (_t(s["hitting_time_max"]) if s["hitting_time_max"] is not None else
                 f"inf ({s['count'] - s['converged']} did not converge within tf={c['tf']:g} s)")
        out.append(f"worst hitting time: {worst}; over the converged only: max "
                   f"{_t(s['hitting_time_max_converged'])}, median {_t(s['hitting_time_median'])}")
    for i, (t, st, nm) in enumerate(zip(d["hitting_time"][:10], d["status"][:10], d["near_miss"])):
        out.append(f"  [{i}] {st}: {_t(t, 6)}" + (" (near miss)" if nm else ""))
    if s["count"] > 10:
        out.append(f"  ... {s['count'] - 10} more (--json or --out for all)")
    return out


def floquet(f) -> list:
    out = []
    P = f.params
    for idx in np.ndindex(f.shape):
        e = f.efold_time[idx]
        out.append(f"k_u={P['k_u'][idx]:g} k_v={P['k_v'][idx]:g} M={P['M'][idx]:g} T={P['T'][idx]:g}: "
                   f"rho={f.spectral_radius[idx]:.6f} e-fold " + (f"{e:.2f} s" if np.isfinite(e) else
                                                                 "inf (no local decay)" if e > 0 else "-"))
    return out


def settle(res, d) -> list:
    n_adv = f" and {res.adversarial['simulations']} adversarial candidates" if res.adversarial else ""
    est = "none converged" if res.T_estimate is None else _t(res.T_estimate)
    out = [f"T(eps={res.eps:g}, r={res.r:g}) >= {est}: a lower bound, the largest hitting time found "
           f"in {res.samples} draws{n_adv}; not converged: {res.not_converged_fraction:.2%}",
           f"measure: {d['measure_description']}"]
    if res.worst_x0 is not None:
        out.append(f"worst initial condition: {_state(res.worst_x0)}")
    if res.worst_verified is not None:
        ref = res.worst_hitting_time_reference
        out.append("worst case re-solved by LSODA (rtol 1e-10): "
                   + ("no entry within tf" if ref is None else _t(ref))
                   + ("; verified" if res.worst_verified else
                      f"; NOT verified: differs by more than {d['verify_tolerance']:g} s"))
    if res.exceedance is not None:
        e = res.exceedance
        out.append(f"with confidence {e['confidence']:g}, less than {e['probability']:.3%} of the "
                   f"measure has a hitting time above {_t(e['threshold'])} (from {e['samples']} "
                   f"draws, {e['draws_above']} above it)")
    if res.tol is not None:
        out.append(f"step for tol {res.tol:g} s: dt up to {res.dt:g} s")
    out.append(f"near misses among the samples: {res.near_miss}"
               + ("" if res.worst_near_miss is None else
                  f"; the worst case is {'' if res.worst_near_miss else 'not '}a near miss"))
    beyond = (lambda v: "beyond tf" if v is None else f"{v:.4f}")
    for q, v in d["quantiles"].items():
        if float(q) < 1:
            out.append(f"  quantile {q}: {beyond(v['value'])} s  ({v['confidence']:.0%} CI "
                       f"{beyond(v['ci_low'])} .. {beyond(v['ci_high'])}, order statistics)")
        else:
            out.append(f"  quantile {q} (the sample maximum): {beyond(v['value'])} s, a lower bound, "
                       "no interval")
    return out + ["note: " + note for note in d["notes"]]


def settle_surface(surf) -> list:
    out = []
    for i, e in enumerate(surf.eps):
        for j, r in enumerate(surf.r):
            t = surf.T_estimate[i, j]
            out.append(f"eps={e:g} r={r:g}: T >= " + (f"{t:.1f} s" if np.isfinite(t) else "- (none converged)")
                       + f" (Floquet {surf.floquet_prediction[i, j]:.1f} s); "
                       f"{surf.near_miss[i, j]} near misses")
    return out


def sweep(ds, best, path) -> list:
    out = [f"wrote {path} ({ds.attrs['elapsed_s']:.1f} s); best worst-case hitting time: "
           + (f"{best['hitting_time_max']:.2f} s at {best['params']} (peak control "
              f"{best['peak_control_max']:.3f}" + ("; a near miss: it can move by about T/2" if
                                                   best.get("near_miss") else "") + ")"
              if best["found"] else "none where every IC converged")]
    if best["found"] and "exceedance" in best:
        out.append(f"  a lower bound from {ds.sizes['ic']} ICs: with confidence 0.95 less than "
                   f"{best['exceedance']:.2%} of the IC measure ({ds.attrs['measure']}) exceeds it")
        iv = (lambda v: "[" + ", ".join("inf" if x is None else f"{x:.1f}" for x in v) + "] s")  # noqa: E731
        if best["runner_up"] is not None:
            ru = best["runner_up"]
            out.append(f"  q0.9 {best['q90']:.1f} s, 95% interval {iv(best['q90_interval'])}; runner-up "
                       f"{ru['hitting_time_max']:.2f} s at {ru['params']}, q0.9 interval "
                       f"{iv(ru['q90_interval'])}: " + ("the intervals overlap, the sample cannot tell "
                                                         "them apart" if best["overlaps_runner_up"]
                                                         else "the intervals do not overlap"))
    return out


def grad(res, d) -> list:
    out = [f"{d['metric']} = {d['value']:.10g}" + (f"   ({d['nan_reason']})" if "nan_reason" in d else "")]
    for k, v in d["gradient"].items():
        line = f"  d/d{k:<3} = " + ("NaN" if v is None else f"{v: .8g}")
        if res.check:
            line += (f"   other mode {res.check['other_mode'][k]: .8g}"
                     f"   central difference {res.check['finite_difference'][k]: .8g}")
        out.append(line)
    if res.check:
        out.append(f"  max relative difference: other mode {res.check['max_rel_diff_other_mode']:.2e}, "
                   f"finite differences {res.check['max_rel_diff_finite_difference']:.2e}")
    return out


def tune(d) -> list:
    p = (lambda q: ", ".join(f"{k}={v:.4g}" for k, v in q.items()))
    w = (lambda v: "inf" if v is None else f"{v:.2f}")
    out = [f"initial: {p(d['initial'])}", f"final:   {p(d['final'])}",
           f"worst hitting time (plain simulation, {d['config']['count']} training ICs): "
           f"{w(d['worst_hitting_time_initial'])} s -> {w(d['worst_hitting_time_final'])} s; peak control "
           f"{d['peak_control_initial']:.4g} -> {d['peak_control_final']:.4g}"
           + (f" (bound {d['peak_control_bound']:.4g})" if d["peak_control_bound"] else "")]
    if d["held_out"]:
        h = d["held_out"]
        out.append(f"held out ({int(h['count'])} fresh ICs): {w(h['worst_hitting_time_initial'])} s -> "
                   f"{w(h['worst_hitting_time_final'])} s; peak control {h['peak_control_initial']:.4g} -> "
                   f"{h['peak_control_final']:.4g}")
    return out


def plan(p) -> list:
    step = f"dt {p.dt:g} s, {p.steps_per_period} steps per period" if p.tol is None else f"tol {p.tol:g} s"
    return [f"plan: {p.trajectories} trajectories (batch {tuple(p.batch_shape)}) to tf = {p.tf:g} s; {step}",
            f"  at most {p.steps_max} steps per trajectory; {p.device_calls or 'tol-chosen'} device call(s) "
            f"on {p.devices} device(s)",
            f"  memory about {p.memory_bytes / 2**20:.1f} MiB ({p.recorded_periods} recorded periods, "
            f"{p.stored_states} stored states per trajectory); nothing was run (--dry-run)"]
