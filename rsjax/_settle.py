"""T(eps, r) of Theorem 2, estimated from below: the largest hitting time over sampled initial
conditions in the ball |x^(0)| <= r, with the survival curve P(tau > t), bootstrap confidence
intervals of its quantiles, and an adversarial search for the worst initial condition.

Every number reported is a plain simulation's: adversarial candidates are scored by simulate() itself.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ._params import Params, params as make_params, positive_scalar
from ._simulate import Options, simulate

QUANTILES = (0.5, 0.9, 0.99, 1.0)


def _check_step(dt, tol) -> None:
    """dt or tol, as simulate takes them, checked before anything is sampled or compiled."""
    if tol is not None:
        if dt is not None:
            raise ValueError("dt: give dt or tol, not both")
        positive_scalar("tol", tol)


def sample_ics(count: int, r: float, seed: int, kind: str = "mixed") -> np.ndarray:
    """Initial conditions in R^5: "sphere" (uniform on |x| = r), "ball" (uniform in |x| <= r), or
    "mixed" (half of each; the sphere half first)."""
    rng = np.random.default_rng(seed)
    if kind == "mixed":
        n_s = (count + 1) // 2
        return np.concatenate([sample_ics(n_s, r, seed, "sphere"),
                               sample_ics(count - n_s, r, seed + 1, "ball")])
    g = rng.normal(size=(count, 5))
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    if kind == "sphere":
        return r * g
    if kind == "ball":
        return r * g * rng.uniform(size=(count, 1)) ** (1 / 5)
    raise ValueError(f"kind: must be 'sphere', 'ball' or 'mixed', got {kind!r}")


@dataclasses.dataclass
class Settle:
    eps: float
    r: float
    T_estimate: float | None         # max hitting time found: a lower bound of T(eps, r)
    worst_x0: list | None
    quantiles: dict                  # q -> {"value", "ci_low", "ci_high"} of the hitting time
    not_converged_fraction: float
    failed_fraction: float
    samples: int
    tf: float
    hitting_times: np.ndarray        # NaN where not converged
    initial_states: np.ndarray
    adversarial: dict | None = None
    near_miss: int = 0               # samples whose hitting time is a near miss (Solution.near_miss)
    worst_near_miss: bool | None = None   # whether T_estimate's trajectory is one (None: no T_estimate)
    near_miss_flags: np.ndarray | None = None   # per sample
    tol: float | None = None         # simulate(tol=), else None (the step was dt)
    dt: float | None = None          # the step used (with tol: the largest)

    def survival(self, t):
        """P(tau > t), counting a trajectory that did not converge within tf as tau > t."""
        tau = np.where(np.isfinite(self.hitting_times), self.hitting_times, np.inf)
        t = np.asarray(t, dtype=float)
        return (tau[None, :] > t.reshape(-1, 1)).mean(axis=1).reshape(t.shape)

    def to_dict(self) -> dict:
        d = {"eps": self.eps, "r": self.r, "T_estimate": self.T_estimate, "worst_x0": self.worst_x0,
             "quantiles": self.quantiles, "not_converged_fraction": self.not_converged_fraction,
             "failed_fraction": self.failed_fraction, "samples": self.samples, "tf": self.tf,
             "near_miss": self.near_miss, "worst_near_miss": self.worst_near_miss,
             "tol": self.tol, "dt": self.dt, "lower_bound_only": True}
        if self.not_converged_fraction > 0:
            d["warning"] = (f"{self.not_converged_fraction:.3%} of the samples did not converge within "
                            f"tf={self.tf:g} s: T(eps, r) exceeds tf, T_estimate is only the largest "
                            "hitting time seen")
        if self.adversarial is not None:
            d["adversarial"] = self.adversarial
        return d

    def plot(self, ax=None):
        """The survival curve P(tau > t) with the quantiles marked."""
        import matplotlib.pyplot as plt

        if ax is None:
            ax = plt.subplots(figsize=(7, 4))[1]
        t = np.linspace(0, self.tf, 1000)
        ax.step(t, self.survival(t), where="post", label="P(tau > t)")
        for q, v in self.quantiles.items():
            if v["value"] is not None:
                ax.axvline(v["value"], ls=":", lw=0.8, color="gray")
        if self.T_estimate is not None:
            ax.axvline(self.T_estimate, color="k", lw=1, label=f"max {self.T_estimate:.1f} s")
        ax.set_xlabel("t [s]")
        ax.set_ylabel("P(tau > t)")
        ax.set_title(f"Survival of the hitting time, eps={self.eps:g}, |x(0)| <= {self.r:g}")
        ax.grid(True, alpha=0.3)
        ax.legend()
        return ax


def _quantiles(ht: np.ndarray, rng, n_boot: int = 200) -> dict:
    # tau = inf for a trajectory that did not converge: a quantile that lands there is reported null
    tau = np.sort(np.where(np.isfinite(ht), ht, np.inf))
    out = {}
    for q in QUANTILES:
        with np.errstate(invalid="ignore"):   # inf - inf inside numpy's quantile; values stay exact
            val = float(np.quantile(tau, q, method="inverted_cdf"))
            boots = np.quantile(rng.choice(tau, size=(n_boot, tau.size)), q, axis=1, method="inverted_cdf")
            lo, hi = np.quantile(boots, [0.025, 0.975], method="inverted_cdf")
        fin = lambda v: float(v) if np.isfinite(v) else None  # noqa: E731
        out[str(q)] = {"value": fin(val), "ci_low": fin(lo), "ci_high": fin(hi)}
    return out


def adversarial_search(budget: int, r: float, seed: int, p: Params, tf: float, dt: float | None,
                       options: Options, generations: int = 4, *, tol: float | None = None,
                       with_near_miss: bool = False) -> tuple:
    """A (mu, lambda) evolution strategy on the sphere |x| = r maximising the hitting time, with
    ``budget`` simulations in all. Generation 0 is uniform; each later one perturbs the best eighth
    with a shrinking step and projects back on the sphere. Returns every candidate and its hitting
    time (+inf for one that does not converge within tf: the worst possible), and with
    ``with_near_miss`` also each candidate's Solution.near_miss. ``dt`` or ``tol`` as in simulate."""
    per = max(8, budget // generations)
    rng = np.random.default_rng(seed + 7919)
    pop = sample_ics(per, r, seed + 7919, "sphere")
    xs, ts, nms = [], [], []
    sigma = 0.3
    for g in range(generations):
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


def settle(eps: float = 0.05, r: float = 1.0, *, samples: int = 4096, seed: int = 0,
           params: Params | None = None, tf: float = 600.0, dt: float | None = None,
           tol: float | None = None, adversarial: bool = False, kind: str = "mixed",
           options: Options | None = None) -> Settle:
    """Estimate T(eps, r) from below by sampling (and optionally adversarial search).

    dt (default 0.01 s) or tol: the step, as in simulate (tol chooses it per trajectory and checks
    it by step doubling). ``near_miss`` counts the samples whose hitting time is a near miss
    (Solution.near_miss; Options.near_miss_margin sets the margin), ``worst_near_miss`` says whether
    the trajectory of T_estimate is one: then a relative change of that margin in eps, the state or
    the step can move T_estimate by about T/2."""
    eps = positive_scalar("eps", eps)
    r = positive_scalar("r", r)
    if not isinstance(samples, (int, np.integer)) or samples < 1:
        raise ValueError(f"samples: must be a positive integer, got {samples!r}")
    _check_step(dt, tol)
    p = (params or make_params())._replace(eps=eps)
    # settling needs hitting times and statuses only: skip the per-step records unless asked
    options = options or Options(records=False)
    x0 = sample_ics(int(samples), r, seed, kind)
    sol = simulate(x0, p, tf=tf, dt=dt, tol=tol, options=options)
    ht = sol.hitting_time
    conv = sol.converged
    near = np.asarray(sol.near_miss, bool)
    worst_i = int(np.nanargmax(np.where(conv, ht, -np.inf))) if conv.any() else None
    res = Settle(
        eps=eps, r=r, T_estimate=float(ht[worst_i]) if worst_i is not None else None,
        worst_x0=x0[worst_i].tolist() if worst_i is not None else None,
        quantiles=_quantiles(ht, np.random.default_rng(seed + 1)),
        not_converged_fraction=float((~conv & ~sol.failed).mean()),
        failed_fraction=float(sol.failed.mean()), samples=int(samples), tf=float(sol.config["tf"]),
        hitting_times=ht, initial_states=x0, near_miss=int(near.sum()),
        worst_near_miss=bool(near[worst_i]) if worst_i is not None else None, near_miss_flags=near,
        tol=sol.config.get("tol"), dt=float(sol.config["dt"]))
    if adversarial:
        xs, ts, nms = adversarial_search(int(samples), r, seed, p, tf, dt, options, tol=tol,
                                         with_near_miss=True)
        finite = np.isfinite(ts)
        i = int(np.argmax(np.where(finite, ts, -np.inf)))
        sphere_max = float(np.nanmax(np.where(conv[: (samples + 1) // 2], ht[: (samples + 1) // 2], np.nan))) \
            if conv[: (samples + 1) // 2].any() else None
        res.adversarial = {
            "T_estimate": float(ts[i]) if finite.any() else None,
            "worst_x0": xs[i].tolist() if finite.any() else None,
            "not_converged": int(np.isposinf(ts).sum()),
            "near_miss": int(nms.sum()),
            "worst_near_miss": bool(nms[i]) if finite.any() else None,
            "simulations": int(len(ts)),
            "uniform_max": res.T_estimate,
            "uniform_sphere_max": sphere_max,
        }
        if finite.any() and (res.T_estimate is None or ts[i] > res.T_estimate):
            res.T_estimate, res.worst_x0 = float(ts[i]), xs[i].tolist()
            res.worst_near_miss = bool(nms[i])
    return res


def settle_surface(eps_values, r_values, *, samples: int = 512, seed: int = 0,
                   params: Params | None = None, tf: float = 600.0, dt: float | None = None,
                   tol: float | None = None, options: Options | None = None) -> dict:
    """T(eps, r) lower bounds over grids of eps and r, with the local Floquet prediction
    T ~ period * ln(r / eps) / ln(1 / rho) beside them; ``near_miss`` counts, per (eps, r), the
    samples whose hitting time is a near miss. dt or tol, and options, as in settle."""
    from ._floquet import floquet

    _check_step(dt, tol)
    p = params or make_params()
    rho = float(np.asarray(floquet(p).spectral_radius))
    T_period = float(np.asarray(p.T))
    eps_values = np.atleast_1d(np.asarray([positive_scalar("eps", e) for e in np.ravel(eps_values)]))
    r_values = np.atleast_1d(np.asarray([positive_scalar("r", r) for r in np.ravel(r_values)]))
    est = np.full((eps_values.size, r_values.size), np.nan)
    near = np.zeros((eps_values.size, r_values.size), np.int64)
    for i, e in enumerate(eps_values):
        for j, r in enumerate(r_values):
            s = settle(e, r, samples=samples, seed=seed, params=p, tf=tf, dt=dt, tol=tol, options=options)
            est[i, j] = np.nan if s.T_estimate is None else s.T_estimate
            near[i, j] = s.near_miss
    pred = T_period * np.log(r_values[None, :] / eps_values[:, None]) / np.log(1.0 / rho)
    return {"eps": eps_values, "r": r_values, "T_estimate": est, "floquet_prediction": pred,
            "spectral_radius": rho, "near_miss": near}


def plot_surface(surf: dict, ax=None):
    """T(eps, r) lower bounds against r, one line per eps, with the Floquet prediction dashed."""
    import matplotlib.pyplot as plt

    if ax is None:
        ax = plt.subplots(figsize=(7, 4))[1]
    for i, e in enumerate(surf["eps"]):
        line, = ax.plot(surf["r"], surf["T_estimate"][i], "o-", label=f"eps={e:g}, sampled")
        ax.plot(surf["r"], surf["floquet_prediction"][i], "--", color=line.get_color(),
                label=f"eps={e:g}, Floquet")
    ax.set_xlabel("r = |x(0)| bound")
    ax.set_ylabel("T(eps, r) [s]")
    ax.set_title(f"Settling time; Floquet rho = {surf['spectral_radius']:.5f}")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    return ax
