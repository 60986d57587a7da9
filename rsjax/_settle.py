"""T(eps, r) of Theorem 2, estimated from below: the largest hitting time over initial conditions
drawn from a stated measure on the ball |x^(0)| <= r (and, optionally, found by an adversarial
search), with the statistics that sample supports (rsjax._stats, all from scipy.stats): the
Kaplan-Meier survival curve P(tau > t) with its pointwise confidence band (draws that did not
converge by tf right-censored there), order-statistic confidence intervals of the quantiles q < 1,
and, for the maximum, no interval but an exceedance statement: with confidence 1 - alpha, the share
of the measure whose hitting time exceeds T_estimate is below p = 1 - alpha^(1/n), n the number of
draws from the measure (adversarial candidates are not such draws and are counted apart).

The worst initial condition is re-solved by an independent adaptive solver (SciPy LSODA at rtol
1e-10, atol 1e-12) before it is reported: worst_hitting_time_reference, worst_verified.

Every number reported is a plain simulation's: adversarial candidates are scored by simulate() itself.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from . import _checks
from ._ics import MEASURE, sample_ics
from ._options import TF
from ._params import Params
from ._params import params as make_params
from ._precision import scoped
from ._simulate import Options, simulate
from ._solution import Solution
from ._stats import alpha_of, exceedance_bound, kaplan_meier, quantile_interval, survival_at

QUANTILES = (0.5, 0.9, 0.99, 1.0)
MEASURES = {
    "sphere": "uniform on the sphere |x^(0)| = r",
    "ball": "uniform in the ball |x^(0)| <= r",
    "mixed": "the 50/50 mixture of uniform on the sphere |x^(0)| = r and uniform in the ball "
    "|x^(0)| <= r, sampled stratified (the first half on the sphere)",
}
log = logging.getLogger("rsjax")
VERIFY_TOLERANCE = 0.02  # s: the engine's worst hitting time and LSODA's must agree this well


def verify_hitting_time(
    x0, p: Params, tf: float, t_engine: float, tolerance: float = VERIFY_TOLERANCE
) -> tuple:
    """Re-solve one initial condition with SciPy's LSODA at rtol 1e-10, atol 1e-12 (an independent
    adaptive solver with its own event location): (reference hitting time or None, verified), where
    verified means both hit and agree within ``tolerance`` seconds."""
    from ._oracles import scipy_hitting_time

    q = Params(*(float(np.asarray(v)) for v in p))
    try:
        t_ref, _ = scipy_hitting_time(np.asarray(x0, float), q, tf=tf, method="LSODA", rtol=1e-10, atol=1e-12)
    except RuntimeError:
        return None, False
    return t_ref, bool(t_ref is not None and abs(t_ref - t_engine) <= tolerance)


@dataclasses.dataclass(frozen=True, eq=False)
class Settle:
    """T(eps, r) of Theorem 2 estimated from below (rsjax.settle): the largest hitting time found
    (T_estimate), the statistics of the sampled hitting times, and what makes them fragile."""

    eps: float
    r: float
    T_estimate: float | None  # max hitting time found: a lower bound of T(eps, r)
    worst_x0: list | None
    quantiles: dict  # q -> {"value", "ci_low", "ci_high"} (q < 1), {"value"} at q = 1
    not_converged_fraction: float
    failed_fraction: float
    samples: int  # draws from the measure (adversarial candidates not included)
    tf: float
    hitting_times: np.ndarray  # NaN where not converged
    initial_states: np.ndarray
    adversarial: dict | None = None
    near_miss: int = 0  # samples whose hitting time is a near miss (Solution.near_miss)
    worst_near_miss: bool | None = None  # whether T_estimate's trajectory is one (None: no T_estimate)
    near_miss_flags: np.ndarray | None = None  # per sample
    tol: float | None = None  # simulate(tol=), else None (the step was dt)
    dt: float | None = None  # the step used (with tol: the largest)
    measure: str = MEASURE  # what the samples were drawn from (MEASURES)
    confidence: float = 0.95
    survival_curve: dict | None = None  # Kaplan-Meier {t, S, lo, hi} of the samples
    exceedance: dict | None = None  # {probability, confidence, samples, measure, ...}
    worst_hitting_time_reference: float | None = None  # LSODA's, from worst_x0
    worst_verified: bool | None = None  # engine and LSODA agree within VERIFY_TOLERANCE
    # the sampled batch's rsjax.Solution: every draw's result, and its stored states where settle
    # was given Options(store_every=m) (solution.with_trajectory(i) then reruns nothing)
    solution: Solution | None = dataclasses.field(default=None, repr=False)

    @property
    def beyond_tf(self) -> float:
        """The share of the draws that had not entered the eps-ball by tf (not failed): where it is
        above 0, T(eps, r) > tf is what the run shows, and T_estimate (the largest hitting time
        among the draws that converged) is no worst case. An adversarial candidate that did not
        converge counts too (the share is then at least 1 / samples)."""
        share = float(self.not_converged_fraction)
        if share == 0 and self.adversarial and self.adversarial.get("not_converged"):
            share = 1.0 / max(self.samples, 1)
        return share

    @property
    def worst_text(self) -> str:
        """The worst case as every report writes it: ``> 600 s`` where some draws had not
        converged by tf, else T_estimate (``137.9164 s``), or ``none converged``."""
        if self.beyond_tf > 0:
            return f"> {self.tf:g} s"
        return "none converged" if self.T_estimate is None else f"{self.T_estimate:.4f} s"

    def survival(self, t):
        """P(tau > t), the Kaplan-Meier estimate from the samples (a trajectory that did not
        converge within tf is censored there, so it counts as tau > t for every t <= tf)."""
        assert self.survival_curve is not None, "settle computes the curve of every Settle"
        return survival_at(self.survival_curve, t)

    def notes(self) -> list:
        """One line each for what a reader of T_estimate must know: censoring, a near-miss or
        unverified worst case."""
        out = []
        if self.beyond_tf > 0:
            out.append(
                f"{self.beyond_tf:.3%} of the samples did not converge within tf={self.tf:g} s: "
                "T(eps, r) exceeds tf, and T_estimate is only the largest hitting time among those "
                "that converged"
            )
        if self.failed_fraction > 0:
            out.append(
                f"{self.failed_fraction:.3%} of the samples failed (the integration broke down): "
                "their hitting times are unknown, and T_estimate leaves them out"
            )
        if self.worst_near_miss:
            out.append(
                "the worst case is a near miss: its hitting time is ill-conditioned and can "
                "move by about T/2 under a relative change of near_miss_margin in eps, the "
                "state or the step"
            )
        if self.worst_verified is False:
            ref = (
                "no entry within tf"
                if self.worst_hitting_time_reference is None
                else f"{self.worst_hitting_time_reference:.4f} s"
            )
            out.append(
                f"the worst case is NOT verified: LSODA (rtol 1e-10) gives {ref} against "
                f"{self.T_estimate:.4f} s (tolerance {VERIFY_TOLERANCE:g} s)"
            )
        return out

    def to_dict(self) -> dict:
        d = {
            "eps": self.eps,
            "r": self.r,
            "T_estimate": self.T_estimate,
            "worst_x0": self.worst_x0,
            "T_estimate_is": (
                f"the largest hitting time among the draws that converged; not the worst case: "
                f"{self.beyond_tf:.2%} of the draws had not converged by tf, so T(eps, r) > tf"
                if self.beyond_tf > 0
                else "a lower bound of T(eps, r): the largest hitting time found"
            ),
            "worst": self.worst_text,
            "beyond_tf": self.beyond_tf,
            "quantiles": self.quantiles,
            "not_converged_fraction": self.not_converged_fraction,
            "failed_fraction": self.failed_fraction,
            "samples": self.samples,
            "tf": self.tf,
            "measure": self.measure,
            "measure_description": MEASURES[self.measure],
            "confidence": self.confidence,
            "survival": self.survival_curve,
            "exceedance": self.exceedance,
            "worst_hitting_time_reference": self.worst_hitting_time_reference,
            "worst_verified": self.worst_verified,
            "verify_tolerance": VERIFY_TOLERANCE,
            "near_miss": self.near_miss,
            "worst_near_miss": self.worst_near_miss,
            "tol": self.tol,
            "dt": self.dt,
            "lower_bound_only": True,
            "notes": self.notes(),
        }
        if self.beyond_tf > 0:
            d["warning"] = self.notes()[0]
        if self.adversarial is not None:
            d["adversarial"] = self.adversarial
        return d

    def to_xarray(self):
        """A CF-conventional Dataset: per sample (dim "sample") the hitting time, initial state and
        near-miss flag; the Kaplan-Meier curve and its band over "time"; the scalars as attributes."""
        import xarray as xr

        from ._cf import annotate

        c = self.survival_curve
        assert c is not None, "settle computes the curve of every Settle"
        ds = xr.Dataset(
            {
                "hitting_time": (("sample",), self.hitting_times),
                "initial_state": (("sample", "state"), self.initial_states),
                "near_miss": (("sample",), np.asarray(self.near_miss_flags, bool)),
                "survival": (("time",), np.asarray(c["S"])),
                "survival_low": (("time",), np.asarray(c["lo"])),
                "survival_high": (("time",), np.asarray(c["hi"])),
            },
            coords={
                "sample": np.arange(self.samples),
                # variable-length strings: a fixed-width unicode coordinate makes zarr warn that
                # its dtype has no Zarr V3 specification on every to_zarr()
                "state": np.array(["x", "y", "z1", "z2", "z3"], dtype=object),
                "time": np.asarray(c["t"]),
            },
        )
        ds.attrs.update(
            {
                k: v
                for k, v in dict(
                    eps=self.eps,
                    r=self.r,
                    tf=self.tf,
                    measure=self.measure,
                    confidence=self.confidence,
                    T_estimate=self.T_estimate,
                    near_miss_count=self.near_miss,
                ).items()
                if v is not None
            }
        )
        return annotate(
            ds,
            title="rsjax.settle: T(eps, r) of Theorem 2 from below",
            config={k: v for k, v in self.to_dict().items() if k not in ("survival", "quantiles")},
        )

    def summary(self):
        """The headline numbers (T_estimate, the quantiles, the exceedance bound, the verdicts) as a
        dict that prints as ``rsjax settle``'s text (rsjax.Summary)."""
        from ._summary import SETTLE_KEYS, Summary, settle_lines

        d = self.to_dict()
        return Summary({k: d[k] for k in SETTLE_KEYS}, settle_lines(self, d))

    def _head(self) -> str:
        return f"eps={self.eps:g} r={self.r:g}: {self.samples} draws ({self.measure}), tf {self.tf:g} s"

    def __repr__(self) -> str:
        from ._summary import short_repr

        return short_repr("Settle", self._head(), self.summary().lines)

    def _repr_html_(self) -> str:
        from ._summary import html_repr

        s = self.summary()
        return html_repr(
            "Settle",
            self._head(),
            s.lines,
            {
                k: s[k]
                for k in ("T_estimate", "samples", "not_converged_fraction", "near_miss", "worst_verified")
            },
        )

    def plot(self, ax=None):
        """The Kaplan-Meier survival curve P(tau > t) on a log scale with its pointwise band, the
        order-statistic intervals of the quantiles q < 1, and T_estimate, a lower bound; on ``ax``
        where given, else on a new figure. Returns the matplotlib Figure."""
        from ._plot._settle import plot_survival

        return plot_survival(self, ax)


def _quantiles(tau: np.ndarray, confidence: float) -> dict:
    """q < 1: the quantile and its order-statistic interval; q = 1: the sample maximum alone, a lower
    bound of the worst case (no interval: nothing in a sample bounds its maximum from above)."""
    out = {}
    for q in QUANTILES:
        if q < 1:
            out[str(q)] = quantile_interval(tau, q, confidence)
        else:
            m = float(np.max(tau))
            out[str(q)] = {
                "value": m if np.isfinite(m) else None,
                "lower_bound": True,
                "note": "the sample maximum: a lower bound, no interval (see exceedance)",
            }
    return out


@scoped  # float64 inside, whatever the caller's JAX (rsjax._precision)
def adversarial_search(
    budget: int,
    r: float,
    seed: int,
    p: Params,
    tf: float,
    dt: float | None,
    options: Options,
    generations: int = 4,
    *,
    tol: float | None = None,
    with_near_miss: bool = False,
    progress: bool = False,
) -> tuple:
    """A (mu, lambda) evolution strategy on the sphere |x| = r maximising the hitting time, with
    ``budget`` simulations in all. Generation 0 is uniform; each later one perturbs the best eighth
    with a shrinking step and projects back on the sphere. Returns every candidate and its hitting
    time (+inf for one that does not converge within tf: the worst possible), and with
    ``with_near_miss`` also each candidate's Solution.near_miss. ``dt`` or ``tol`` as in simulate;
    ``progress``: a tqdm bar over the generations on stderr."""
    from tqdm import tqdm

    per = max(8, budget // generations)
    rng = np.random.default_rng(seed + 7919)
    pop = sample_ics(per, r, seed + 7919, "sphere")
    xs, ts, nms = [], [], []
    sigma = 0.3
    for g in tqdm(
        range(generations),
        desc="adversarial search",
        unit="generation",
        disable=not progress,
        dynamic_ncols=True,
    ):
        n_this = per if g < generations - 1 else budget - per * (generations - 1)
        if g:
            elite = np.concatenate(xs)[np.argsort(-np.concatenate(ts))[: max(1, per // 8)]]
            parents = elite[rng.integers(0, len(elite), size=n_this)]
            cand = parents + sigma * r * rng.normal(size=parents.shape)
            pop = r * cand / np.linalg.norm(cand, axis=1, keepdims=True)
            sigma *= 0.5
        pop = pop[:n_this]
        sol = simulate(pop, p, tf=tf, dt=dt, tol=tol, options=options)
        tau = np.where(sol.converged, sol.hitting_time, np.inf)
        tau = np.where(sol.failed, -np.inf, tau)
        xs.append(pop)
        ts.append(tau)
        nms.append(np.asarray(sol.near_miss, bool))
    if with_near_miss:
        return np.concatenate(xs), np.concatenate(ts), np.concatenate(nms)
    return np.concatenate(xs), np.concatenate(ts)


def _adversarial(samples, r, seed, p, tf, dt, tol, options, progress, x0, ht, conv, T_est):
    """settle's adversarial search beside the sampled draws: returns its report (settle's
    ``adversarial`` dict) and, where it found a slower case than the draws, (T_estimate, worst_x0,
    worst_near_miss) of that case (else None)."""
    xs, ts, nms = adversarial_search(
        samples, r, seed, p, tf, dt, options, tol=tol, with_near_miss=True, progress=progress
    )
    finite = np.isfinite(ts)
    i = int(np.argmax(np.where(finite, ts, -np.inf)))
    # the sphere draws of the measure: all of "sphere", half of "mixed", none of "ball"
    on_sphere = np.isclose(np.linalg.norm(x0, axis=1), r)
    sphere_max = float(np.max(ht[conv & on_sphere])) if (conv & on_sphere).any() else None
    adv = {
        "T_estimate": float(ts[i]) if finite.any() else None,
        "worst_x0": xs[i].tolist() if finite.any() else None,
        "not_converged": int(np.isposinf(ts).sum()),
        "near_miss": int(nms.sum()),
        "worst_near_miss": bool(nms[i]) if finite.any() else None,
        "simulations": int(len(ts)),
        "measure": "none: an evolution-strategy search on the sphere |x^(0)| = r; its candidates "
        "are not draws from the sampled measure and are not counted in samples",
        "uniform_max": T_est,
        "uniform_sphere_max": sphere_max,
    }
    if finite.any() and (T_est is None or ts[i] > T_est):
        return adv, (float(ts[i]), xs[i].tolist(), bool(nms[i]))
    return adv, None


def _exceedance(tau, T_est: float, samples: int, confidence: float, measure: str) -> dict:
    """The exceedance bound at T_estimate over the ``samples`` draws (censored hitting times
    ``tau``), with its statement in words."""
    above = int(np.sum(tau > T_est))
    return {
        "probability": exceedance_bound(above, samples, confidence),
        "confidence": confidence,
        "alpha": alpha_of(confidence),
        "samples": samples,
        "measure": measure,
        "threshold": T_est,
        "draws_above": above,
        "statement": f"with confidence {confidence:g}, the share of initial conditions under the "
        f"measure ({MEASURES[measure]}) whose hitting time exceeds T_estimate is "
        f"below probability"
        + (" = 1 - (1 - confidence)^(1/samples)" if not above else f" ({above} of the draws exceed it)"),
    }


@scoped  # float64 inside, whatever the caller's JAX (rsjax._precision)
def settle(
    eps: float = 0.05,
    radius: float = 1.0,
    *,
    count: int = 4096,
    seed: int = 0,
    params: Params | None = None,
    tf: float = TF,
    dt: float | None = None,
    tol: float | None = None,
    adversarial: bool = False,
    measure: str = MEASURE,
    confidence: float = 0.95,
    verify: bool = True,
    options: Options | None = None,
    progress: bool = False,
    **renamed,
) -> Settle:
    """Estimate T(eps, r) from below, r = ``radius``, by sampling ``count`` initial conditions
    from ``measure`` (the names of the TOML's [initial_conditions]; ``r=`` and ``samples=`` are
    accepted as their former spellings)
    ("sphere", "ball" or "mixed", see MEASURES), and optionally by adversarial search.

    dt (default 0.01 s) or tol: the step, as in simulate (tol: each trajectory's own adaptive
    steps, certified by a second, coarser run). The statistics (from scipy.stats) are over the draws
    from the measure only: the Kaplan-Meier survival curve with its pointwise ``confidence`` band,
    order-statistic intervals of the quantiles q < 1, and the exceedance bound at T_estimate
    (with none of the n draws above it, 1 - (1 - confidence)^(1/n); draws that did not converge
    count as above).
    T_estimate is the largest hitting time found, a lower bound of T(eps, r), with no interval.
    With ``verify``, its initial condition is re-solved by SciPy's LSODA (worst_verified).
    ``near_miss`` counts the samples whose hitting time is a near miss (Solution.near_miss;
    Options.near_miss_margin sets the margin), ``worst_near_miss`` says whether the trajectory of
    T_estimate is one: then a relative change of that margin in eps, the state or the step can move
    T_estimate by about T/2."""
    radius, count = _renamed(renamed, radius, count)
    eps = _checks.positive_scalar("eps", eps)
    r = _checks.positive_scalar("radius", radius)
    samples = _checks.integer("count", count)
    measure = _checks.choice("measure", measure, MEASURES)
    confidence = _checks.number_in("confidence", confidence, 0.0, 1.0, lo_open=True)
    _checks.step(dt, tol)
    p = (params or make_params())._replace(eps=eps)
    # settling needs hitting times and statuses only: skip the per-step records unless asked
    options = Options(records=False) if options is None else Options.from_dict(options)
    x0 = sample_ics(int(samples), r, seed, measure)
    log.info("settle: %d draws (%s) of radius %g, eps %g, to tf = %g s", samples, measure, r, eps, tf)
    sol = simulate(x0, p, tf=tf, dt=dt, tol=tol, options=options, progress=progress)
    res = from_solutions(x0, [sol], eps=eps, r=r, measure=measure, confidence=confidence)
    if adversarial:
        conv = np.asarray(sol.converged)
        adv, found = _adversarial(
            int(samples),
            r,
            seed,
            p,
            tf,
            dt,
            tol,
            options,
            progress,
            x0,
            res.hitting_times,
            conv,
            res.T_estimate,
        )
        res = dataclasses.replace(res, adversarial=adv)
        if found is not None:
            T_est, worst_x0, worst_nm = found
            tau = np.where(conv, res.hitting_times, np.inf)
            res = dataclasses.replace(
                res,
                T_estimate=T_est,
                worst_x0=worst_x0,
                worst_near_miss=worst_nm,
                exceedance=_exceedance(tau, T_est, int(samples), confidence, measure),
            )
    if verify and res.T_estimate is not None:
        log.info("settle: re-solving the worst case (%.4f s) with LSODA", res.T_estimate)
        t_ref, verified = verify_hitting_time(res.worst_x0, p, res.tf, res.T_estimate)
        res = dataclasses.replace(res, worst_hitting_time_reference=t_ref, worst_verified=verified)
    return res


def from_solutions(x0, sols: list, *, eps: float, r: float, measure: str, confidence: float = 0.95) -> Settle:
    """The Settle of the draws ``x0`` (from ``measure`` on the ball of radius ``r``) whose batch ran
    as ``sols``: one Solution, or several over consecutive slices of x0, in order (the same
    numbers as one batch: a trajectory's result does not depend on its batch). No adversarial
    search and no LSODA check (settle adds those); ``solution`` is the batch's Solution where it
    ran as one, else None."""
    flat = lambda name, dtype=None: np.concatenate(
        [np.asarray(getattr(s, name), dtype).reshape(-1) for s in sols]
    )
    ht, conv, failed, near = flat("hitting_time"), flat("converged"), flat("failed"), flat("near_miss", bool)
    first = sols[0]
    tau = np.where(conv, ht, np.inf)  # censored at tf (a failed lane too: conservative)
    tf_used = float(first.tf)
    worst_i = int(np.nanargmax(np.where(conv, ht, -np.inf))) if conv.any() else None
    T_est = float(ht[worst_i]) if worst_i is not None else None
    samples = int(ht.size)
    return Settle(
        eps=eps,
        r=r,
        T_estimate=T_est,
        worst_x0=np.asarray(x0)[worst_i].tolist() if worst_i is not None else None,
        quantiles=_quantiles(tau, confidence),
        not_converged_fraction=float((~conv & ~failed).mean()),
        failed_fraction=float(failed.mean()),
        samples=samples,
        tf=tf_used,
        hitting_times=ht,
        initial_states=np.asarray(x0),
        near_miss=int(near.sum()),
        worst_near_miss=bool(near[worst_i]) if worst_i is not None else None,
        near_miss_flags=near,
        tol=first.tol,
        dt=float(max(float(s.dt) for s in sols)),
        measure=measure,
        confidence=confidence,
        survival_curve=kaplan_meier(tau, tf_used, confidence),
        exceedance=None if T_est is None else _exceedance(tau, T_est, samples, confidence, measure),
        solution=first if len(sols) == 1 else None,
    )


def _renamed(renamed: dict, radius, count):
    """settle's former keywords r= and samples= (now radius= and count=, as in the TOML)."""
    for old, new in (("r", "radius"), ("samples", "count")):
        if old in renamed:
            v = renamed.pop(old)
            if new == "radius":
                radius = v
            else:
                count = v
    if renamed:
        raise TypeError(f"settle() got an unexpected keyword argument {next(iter(renamed))!r}")
    return radius, count
