# pyright: basic
"""How every result reads: ``summary()`` (the headline numbers as a dict that prints as the CLI's
text), a short ``repr`` and an HTML repr for notebooks.

The text lines are made here, once, from the result: the CLI prints ``result.summary()`` (rsjax.cli
formats nothing by hand), so ``print(res.summary())`` in Python and ``rsjax COMMAND`` on the
command line say the same. Times to 0.1 ms, rates to 6 digits: what the integration resolves.
Units are UDUNITS spellings, as the datasets use (``s``, ``s-1``, ``rad s-1``, ``1``).
"""

from __future__ import annotations

import html

import numpy as np

REPR_LINES = 12  # a repr shows the summary's first lines, never more than this many
LISTED = 10  # per-trajectory lines shown by Solution.summary() before "... N more"
# where the trajectories not listed are, in Python (the CLI names its own flags: rsjax.cli._format)
MORE_WHERE = "every one in to_dict() and to_xarray()"


class Summary(dict):
    """A result's headline numbers: a dict (``s["near_miss"]``, ``dict(s)``, JSON-ready) that
    prints as the text the CLI prints for it (``print(s)``, ``s.lines``, ``str(s)``)."""

    def __init__(self, data: dict, lines: list):
        super().__init__(data)
        self.lines = list(lines)

    def __str__(self) -> str:
        return "\n".join(self.lines)

    def __repr__(self) -> str:
        return str(self)

    def _repr_html_(self) -> str:
        return f"<pre>{html.escape(str(self))}</pre>"


def short_repr(name: str, head: str, lines: list) -> str:
    """``<rsjax.NAME head>`` then at most REPR_LINES - 1 lines of the summary, indented."""
    body = [f"  {ln.strip()}" for ln in lines]
    if len(body) > REPR_LINES - 1:
        body = body[: REPR_LINES - 2] + [f"  ... {len(lines) - (REPR_LINES - 2)} more lines: summary()"]
    return "\n".join([f"<rsjax.{name} {head}>"] + body)


def html_repr(name: str, head: str, lines: list, table: dict | None = None) -> str:
    """A notebook's view: the title, a table of the headline numbers where given, the summary."""
    out = [f"<div><p><strong>rsjax.{html.escape(name)}</strong> {html.escape(head)}</p>"]
    if table:
        out.append(
            "<table>"
            + "".join(
                f"<tr><th style='text-align:left'>{html.escape(str(k))}</th>"
                f"<td style='text-align:left'>{html.escape(str(v))}</td></tr>"
                for k, v in table.items()
            )
            + "</table>"
        )
    out.append(f"<pre>{html.escape(chr(10).join(lines))}</pre></div>")
    return "".join(out)


def _t(v, nd=4):
    return "-" if v is None else f"{v:.{nd}f} s"


def _g(v) -> str:
    return f"{float(v):.6g}"


def _state(x):
    return "(" + ", ".join(f"{v:.6g}" for v in x) + ")"


def _point(params: dict) -> str:
    """A grid point as a reader takes it in: ``k_u=4.16, k_v=2`` (4 significant digits, as the
    tuning path prints; the dict behind it keeps every digit)."""
    return ", ".join(f"{k}={float(v):.4g}" for k, v in params.items())


def _fin(v):
    return None if v is None or not np.isfinite(v) else float(v)


# ---- Solution ---------------------------------------------------------------------------------


def _varying(sol) -> list:
    """The parameters that differ between the trajectories of a batch."""
    out = []
    for k in ("k_u", "k_v", "M", "T", "eps"):
        a = np.asarray(sol.params[k])
        if a.size > 1 and not np.all(a == a.reshape(-1)[0]):
            out.append(k)
    return out


def point_labels(sol) -> list:
    """For each trajectory of the batch, in flat order, the point it is: its initial condition's
    index (``ic=j``; ``ic=(j, l)`` for a 2-D set) and the value of every parameter that varies
    across the batch (``k_u=2``), e.g. ``ic=0 k_u=3``."""
    shape = sol.shape
    n = int(np.prod(shape)) if shape else 1
    vary = _varying(sol)
    x = np.asarray(sol.initial_state).reshape(n, 5)
    x_varies = n > 1 and not np.all(x == x[0])
    n_ic = sol.config.get("ic_ndim", 0) if sol.config.get("product") else None
    labels = []
    for i in range(n):
        idx = np.unravel_index(i, shape) if shape else ()
        parts = []
        if n_ic is not None and n_ic > 0:
            j = idx[:n_ic]
            parts.append(f"ic={j[0]}" if len(j) == 1 else f"ic={tuple(int(a) for a in j)}")
        elif n_ic is None and x_varies:
            parts.append(f"ic={i}" if len(shape) == 1 else f"ic={tuple(int(a) for a in idx)}")
        parts += [f"{k}={float(np.asarray(sol.params[k])[idx]):g}" for k in vary]
        labels.append(" ".join(parts) or "x0=" + _state(x[i]))
    return labels


def solution_lines(sol, s: dict, listed: int = LISTED) -> list:
    """The summary's lines: the counts, the step, the worst case, then one line per trajectory for
    the first ``listed`` and a line counting the rest."""
    c = sol.config
    out = [
        f"{s['count']} trajectories: {s['converged']} converged, {s['not_converged']} not "
        f"converged, {s['failed']} failed; {s['near_miss']} near misses (margin "
        f"{c['near_miss_margin']:g})"
    ]
    if c.get("tol") is not None:
        out.append(
            f"step for tol {c['tol']:g} s: dt {c['dt']:g} s (smallest {c['dt_min']:g} s); "
            f"{c['tol_halvings']} trajectories needed a finer step, {c['tol_unverified']} "
            f"could not be verified (flagged near miss)"
        )
    if s["count"] and s["hitting_time_max_converged"] is None:  # none converged
        out.append(
            f"worst hitting time: > {c['tf']:g} s (none of the {s['count']} converged by tf)"
            if s["not_converged"]
            else f"worst hitting time: unknown (none converged, {s['failed']} failed)"
        )
    elif s["hitting_time_max_converged"] is not None:
        if s["not_converged"]:
            worst = (
                f"> {c['tf']:g} s ({s['not_converged']} of {s['count']}, "
                f"{s['not_converged'] / s['count']:.2%}, not converged by tf)"
            )
        elif np.isfinite(s["hitting_time_max"]):
            worst = _t(s["hitting_time_max"])
        else:
            worst = f"unknown ({s['failed']} failed)"
        out.append(
            f"worst hitting time: {worst}; over the converged only: max "
            f"{_t(s['hitting_time_max_converged'])}, median {_t(s['hitting_time_median'])}"
        )
    n = s["count"]
    if n:
        labels = point_labels(sol)
        flat = lambda a: np.asarray(a).reshape(-1)
        for label, t, st, nm in zip(
            labels[:listed], flat(sol.hitting_time), flat(sol.status_names), flat(sol.near_miss)
        ):
            out.append(f"  [{label}] {st}: {_t(_fin(t), 6)}" + (" (near miss)" if nm else ""))
        if n > listed:
            out.append(f"  ... {n - listed} more trajectories: {MORE_WHERE}")
    return out


def solution_repr_lines(sol) -> list:
    """The summary's lines for a repr: as many trajectories listed as fit REPR_LINES, so that the
    last line counts the trajectories not shown (not the summary's lines)."""
    s = sol.summary()
    head = len(solution_lines(sol, s, listed=0)) - (1 if s["count"] > 0 else 0)
    return solution_lines(sol, s, listed=max(0, min(LISTED, REPR_LINES - 2 - head)))


def solution_head(sol) -> str:
    c = sol.config
    step = f"tol {c['tol']:g} s" if c.get("tol") is not None else f"dt {c['dt']:g} s"
    shape = str(tuple(sol.shape)) if len(sol.shape) != 1 else f"({sol.shape[0]},)"
    vary = _varying(sol)
    fixed = ", ".join(
        f"{k}={float(np.asarray(sol.params[k]).reshape(-1)[0]):g}"
        for k in ("k_u", "k_v", "M", "T", "eps")
        if k not in vary
    )
    return f"shape {shape}, tf {c['tf']:g} s, {step}; {fixed}" + (
        f"; varying {', '.join(vary)}" if vary else ""
    )


# ---- Settle, SettleSurface --------------------------------------------------------------------


def settle_lines(res, d) -> list:
    n_adv = f" and {res.adversarial['simulations']} adversarial candidates" if res.adversarial else ""
    where = f"T(eps={res.eps:g}, r={res.r:g})"
    if res.beyond_tf > 0:  # the run shows T > tf: no finite number is its worst case
        head = (
            f"{where} > {res.tf:g} s: {res.beyond_tf:.2%} of the {res.samples} draws{n_adv} had not "
            f"converged by tf = {res.tf:g} s"
            + ("" if res.T_estimate is None else f" (the slowest that did: {_t(res.T_estimate)})")
        )
    else:
        est = "none converged" if res.T_estimate is None else _t(res.T_estimate)
        head = (
            f"{where} >= {est}: a lower bound, the largest hitting time found in {res.samples} "
            f"draws{n_adv}; not converged: {res.not_converged_fraction:.2%}"
        )
    out = [head, f"measure: {d['measure_description']}"]
    if res.worst_x0 is not None:
        out.append(f"worst initial condition: {_state(res.worst_x0)}")
    if res.worst_verified is not None:
        ref = res.worst_hitting_time_reference
        out.append(
            "worst case re-solved by LSODA (rtol 1e-10): "
            + ("no entry within tf" if ref is None else _t(ref))
            + (
                "; verified"
                if res.worst_verified
                else f"; NOT verified: differs by more than {d['verify_tolerance']:g} s"
            )
        )
    if res.exceedance is not None:
        e = res.exceedance
        out.append(
            f"with confidence {e['confidence']:g}, less than {e['probability']:.3%} of the "
            f"measure has a hitting time above {_t(e['threshold'])} (from {e['samples']} "
            f"draws, {e['draws_above']} above it)"
        )
    if res.tol is not None:
        out.append(f"step for tol {res.tol:g} s: dt up to {res.dt:g} s")
    out.append(
        f"near misses among the samples: {res.near_miss}"
        + (
            ""
            if res.worst_near_miss is None
            else f"; the worst case is {'' if res.worst_near_miss else 'not '}a near miss"
        )
    )
    beyond = lambda v: "beyond tf" if v is None else f"{v:.4f} s"
    for q, v in d["quantiles"].items():
        if float(q) < 1:
            out.append(
                f"  quantile {q}: {beyond(v['value'])}  ({v['confidence']:.0%} CI "
                f"{beyond(v['ci_low'])} .. {beyond(v['ci_high'])}, order statistics)"
            )
        else:
            out.append(
                f"  quantile {q} (the sample maximum): {beyond(v['value'])}, a lower bound, no interval"
            )
    return out + ["note: " + note for note in d["notes"]]


SETTLE_KEYS = (
    "eps",
    "r",
    "worst",
    "beyond_tf",
    "T_estimate",
    "T_estimate_is",
    "worst_x0",
    "samples",
    "measure",
    "tf",
    "not_converged_fraction",
    "failed_fraction",
    "near_miss",
    "worst_near_miss",
    "worst_verified",
    "worst_hitting_time_reference",
    "exceedance",
    "quantiles",
    "tol",
    "dt",
    "notes",
)


def surface_lines(surf) -> list:
    out = []
    for i, e in enumerate(surf.eps):
        for j, r in enumerate(surf.r):
            t, share = surf.T_estimate[i, j], surf.beyond_tf[i, j]
            out.append(
                f"eps={e:g} r={r:g}: T "
                + (
                    f"> {surf.tf:g} s ({share:.2%} not converged by tf)"
                    if share > 0
                    else f">= {t:.1f} s"
                    if np.isfinite(t)
                    else ">= - (none converged)"
                )
                + f" (Floquet {surf.floquet_prediction[i, j]:.1f} s); "
                f"{surf.near_miss[i, j]} near misses"
            )
    return out


# ---- Floquet ----------------------------------------------------------------------------------


def floquet_lines(f) -> list:
    out = []
    P = f.params
    for idx in np.ndindex(f.shape):
        e = f.efold_time[idx]
        out.append(
            f"k_u={P['k_u'][idx]:g} k_v={P['k_v'][idx]:g} M={P['M'][idx]:g} T={P['T'][idx]:g}: "
            f"rho={f.spectral_radius[idx]:.6f} e-fold "
            + (f"{e:.2f} s" if np.isfinite(e) else "inf (no local decay)" if e > 0 else "-")
        )
    return out


# ---- Gradient, Tuning -------------------------------------------------------------------------


def gradient_lines(res, d) -> list:
    out = [f"{d['metric']} = {d['value']:.10g}" if d["value"] is not None else f"{d['metric']} = NaN"]
    if "nan_reason" in d:
        out[0] += f"   ({d['nan_reason']})"
    for k, v in d["gradient"].items():
        line = f"  d/d{k:<3} = " + ("NaN" if v is None else f"{v: .8g}")
        if res.check:
            line += (
                f"   other mode {res.check['other_mode'][k]: .8g}"
                f"   central difference {res.check['finite_difference'][k]: .8g}"
            )
        out.append(line)
    if res.check:
        out.append(
            f"  max relative difference: other mode {res.check['max_rel_diff_other_mode']:.2e}, "
            f"finite differences {res.check['max_rel_diff_finite_difference']:.2e}"
        )
    return out


def tuning_lines(d) -> list:
    p = _point
    tf = d["config"].get("verify_tf")
    # a worst case of None: some initial condition had not converged by the verdict's tf
    w = lambda v: (f"> {tf:g}" if tf is not None else "inf") if v is None else f"{v:.2f}"
    out = [
        f"initial: {p(d['initial'])}",
        f"final:   {p(d['final'])}",
        f"worst hitting time (plain simulation, {d['config']['count']} training ICs): "
        f"{w(d['worst_hitting_time_initial'])} s -> {w(d['worst_hitting_time_final'])} s; peak control "
        f"{d['peak_control_initial']:.4g} -> {d['peak_control_final']:.4g}"
        + (f" (bound {d['peak_control_bound']:.4g})" if d["peak_control_bound"] else ""),
    ]
    if d["held_out"]:
        h = d["held_out"]
        out.append(
            f"held out ({int(h['count'])} fresh ICs): {w(h['worst_hitting_time_initial'])} s -> "
            f"{w(h['worst_hitting_time_final'])} s; peak control {h['peak_control_initial']:.4g} -> "
            f"{h['peak_control_final']:.4g}"
        )
    return out


# ---- a landscape ------------------------------------------------------------------------------


def landscape_lines(ds, best) -> list:
    from ._params import GAINS

    grid = " x ".join(f"{ds.sizes[k]} {k}" for k in GAINS)
    elapsed = ds.attrs.get("elapsed_s")
    out = [
        f"landscape: {grid} grid points x {ds.sizes['ic']} initial conditions"
        + (f" ({elapsed:.1f} s)" if elapsed is not None else "")
        + "; best worst-case hitting time: "
        + (
            f"{best['hitting_time_max']:.2f} s at {_point(best['params'])} (peak control "
            f"{best['peak_control_max']:.3f}"
            + ("; a near miss: it can move by about T/2" if best.get("near_miss") else "")
            + ")"
            if best["found"]
            else "none where every IC converged"
        )
    ]
    beyond = _beyond_tf(ds)
    if beyond:
        out.append(f"  {beyond}")
    if best["found"] and "exceedance" in best:
        out.append(
            f"  a lower bound from {ds.sizes['ic']} ICs: with confidence 0.95 less than "
            f"{best['exceedance']:.2%} of the IC measure ({ds.attrs['measure']}) exceeds it"
        )
        iv = lambda v: "[" + ", ".join("inf" if x is None else f"{x:.1f}" for x in v) + "] s"  # noqa: E731
        if best["runner_up"] is not None:
            ru = best["runner_up"]
            out.append(
                f"  q0.9 {best['q90']:.1f} s, 95% interval {iv(best['q90_interval'])}; runner-up "
                f"{ru['hitting_time_max']:.2f} s at {_point(ru['params'])}, q0.9 interval "
                f"{iv(ru['q90_interval'])}: "
                + (
                    "the intervals overlap, the sample cannot tell them apart"
                    if best["overlaps_runner_up"]
                    else "the intervals do not overlap"
                )
            )
    return out


def _beyond_tf(ds) -> str:
    """The grid points where some initial condition had not converged by tf (their worst case is
    > tf, not a number), or "" where there are none."""
    import json

    if "hitting_time_max" not in getattr(ds, "data_vars", {}):
        return ""
    worst = np.asarray(ds["hitting_time_max"].values, float)
    n = int((~np.isfinite(worst)).sum())
    if not n:
        return ""
    tf = json.loads(ds.attrs["config"]).get("run", {}).get("tf") if "config" in ds.attrs else None
    bound = f"> {float(tf):g} s" if tf is not None else "beyond tf"
    share = ""
    if "converged_fraction" in ds:
        frac = np.asarray(ds["converged_fraction"].values, float)[~np.isfinite(worst)]
        share = f", {1 - frac.max():.2%} to {1 - frac.min():.2%} of their ICs not converged"
    return (
        f"{n} of {worst.size} grid points have a worst case {bound} (not every IC converged by tf"
        f"{share}): no finite worst case there"
    )
