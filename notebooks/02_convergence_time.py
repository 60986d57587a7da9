# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3 (ipykernel)
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Study 2: how long does convergence take?
#
# **Question.** Theorem 2 promises a time T(eps, r) after which every trajectory started in
# |x^(0)| <= r stays in the ball |x^| < eps, but gives no number. At the paper's parameters (18), how
# large is T(eps, r), measured by uniform sampling and by an adversarial search for the slowest
# initial condition; how are the hitting times distributed (the survival curve P(tau > t)); and does
# the Floquet prediction T ≈ T_period ln(r/eps) / ln(1/rho) of the linearised error system match?
# The paper calls its regulation "fast": is that borne out, and in what sense?
#
# Every estimate of T(eps, r) here is a lower bound: the largest hitting time found by plain
# simulation (`rsjax.settle`, `rsjax.adversarial_search`).

# %%
import os

QUICK = os.environ.get("RSJAX_NOTEBOOK_QUICK") == "1"  # the test suite's small, fast mode

import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Markdown, display

import rsjax

rsjax.use_all_cores()
rsjax.enable_compilation_cache()

p = rsjax.params()  # (18): k_u = 3, k_v = 4, M = 1.5, T = 6, eps = 0.05
if QUICK:  # a smoke test: two (eps, r) pairs, few samples, a coarser step
    EPS, R, PAIRS = [0.2, 0.1], [0.5], [(0.2, 0.5), (0.1, 0.5)]
    N, N_SURV, ADV_GENERATIONS, ADV_BUDGET, TF, DT = 64, 64, 2, 128, 600.0, 0.02
    E0, R0 = 0.1, 0.5  # where the adversarial search and survival look
else:
    EPS, R = [0.2, 0.1, 0.05, 0.02, 0.01], [0.25, 0.5, 1.0, 2.0]
    PAIRS = [(e, r) for e in EPS for r in R]
    N, N_SURV, ADV_GENERATIONS, ADV_BUDGET, TF, DT = 1024, 4096, 4, 2048, 900.0, 0.01
    E0, R0 = 0.05, 1.0  # the paper's eps, the unit ball
SEED = 0
print(f"QUICK={QUICK}: (eps, r) in {PAIRS}, {N} samples each, tf = {TF:g} s, dt = {DT:g} s")

# %% [markdown]
# ## 1. The Floquet rate at the paper's point
#
# The linearised error system over one period has the monodromy matrix whose largest multiplier
# modulus rho is the asymptotic contraction per period. A small error of size r then needs about
# k = ln(r/eps) / ln(1/rho) periods to shrink to eps.

# %%
fl = rsjax.floquet(p)
rho, efold, T_per = float(fl.spectral_radius), float(fl.efold_time), float(p.T)


def floquet_T(eps, r):
    return T_per * np.log(r / eps) / np.log(1.0 / rho)


print(f"rho = {rho:.6f}, e-folding time T/ln(1/rho) = {efold:.1f} s = {efold / T_per:.1f} periods")

# %% [markdown]
# ## 2. T(eps, r) by uniform sampling
#
# For each (eps, r), `rsjax.settle` simulates N initial conditions (half uniform on the sphere
# |x^| = r, half uniform in the ball) and reports the largest hitting time (a lower bound of
# T(eps, r), with no interval), the quantiles q < 1 with distribution-free order-statistic
# intervals, the Kaplan-Meier survival curve, and the fraction not converged within tf.

# %%
settles = {}
rows = []
for e, r in PAIRS:
    s = rsjax.settle(e, r, count=N, seed=SEED, params=p, tf=TF, dt=DT)
    settles[e, r] = s
    # where some draws had not converged by tf, T(eps, r) > tf: no sampled number is its worst case
    T_s = s.T_estimate if s.beyond_tf == 0 else None
    rows.append((e, r, T_s, s.quantiles["0.5"]["value"], floquet_T(e, r), s.not_converged_fraction))
print(
    f"{'eps':>6} {'r':>5} {'T sampled [s]':>14} {'median [s]':>11} {'Floquet [s]':>12} "
    f"{'ratio':>6} {'not conv.':>9}"
)
for e, r, T_s, med, T_f, nc in rows:
    T_txt = f"{T_s:14.1f}" if T_s is not None else f"{'> tf' if nc > 0 else 'none':>14}"
    ratio = f"{T_s / T_f:6.3f}" if T_s is not None else f"{'-':>6}"
    print(f"{e:6g} {r:5g} {T_txt} {med if med is None else round(med, 1):>11} {T_f:12.1f} {ratio} {nc:9.1%}")

# %% [markdown]
# The Floquet prediction is a straight line in ln(r/eps) with slope the e-folding time. A least
# squares fit of the sampled T against ln(r/eps) measures the slope the simulations actually show.

# %%
ok = [(e, r, T_s) for e, r, T_s, *_ in rows if T_s is not None]
arr = np.array([(np.log(r / e), T_s) for e, r, T_s in ok])
pred = np.array([floquet_T(e, r) for e, r, _ in ok])
slope, intercept = np.polyfit(arr[:, 0], arr[:, 1], 1)
worst_gap = float(np.max(np.abs(arr[:, 1] - pred) / pred))
fit_txt = f"{slope:.1f} s · ln(r/eps) {'+' if intercept >= 0 else '-'} {abs(intercept):.1f} s"
print(
    f"fit: T ≈ {fit_txt}   (Floquet: {efold:.1f} s · ln(r/eps)); "
    f"largest relative gap sampled vs Floquet {worst_gap:.1%}"
)

# %% [markdown]
# ## 3. Adversarial search
#
# A (mu, lambda) evolution strategy on the sphere |x^| = r (at eps = 0.05, r = 1 in the full run)
# maximises the hitting time; every candidate is scored by `rsjax.simulate` itself.

# %%
e0, r0 = E0, R0
p0 = p._replace(eps=e0)
xs, ts = rsjax.adversarial_search(
    ADV_BUDGET, r0, SEED, p0, TF, DT, rsjax.Options(), generations=ADV_GENERATIONS
)
finite = np.isfinite(ts)
adv_max = float(ts[finite].max()) if finite.any() else None
adv_worst = xs[np.argmax(np.where(finite, ts, -np.inf))]
base = settles.get((e0, r0)) or rsjax.settle(e0, r0, count=N, seed=SEED, params=p, tf=TF, dt=DT)
uni_max = base.T_estimate
T_lower = max(v for v in (adv_max, uni_max) if v is not None)
per_gen = np.array_split(ts, ADV_GENERATIONS)
print(
    f"adversarial: {len(ts)} simulations, {int(np.isposinf(ts).sum())} not converged, "
    f"max {adv_max:.2f} s at x0 = {np.round(adv_worst, 3).tolist()}"
)
print(
    f"uniform sampling max {uni_max:.2f} s; lower bound T({e0:g}, {r0:g}) >= {T_lower:.2f} s; "
    f"Floquet {floquet_T(e0, r0):.2f} s"
)

# %%
fig, axes = plt.subplots(1, 2, figsize=(13, 4.5))
ax = axes[0]
lr = np.linspace(0, arr[:, 0].max() * 1.05, 50)
for e in EPS:
    pts = [(np.log(r / e), T_s) for ee, r, T_s, *_ in rows if ee == e and T_s is not None]
    if pts:
        ax.plot(*np.array(pts).T, "o", label=f"sampled max, eps = {e:g}")
ax.plot(lr, efold * lr, "k--", label=f"Floquet: {efold:.1f} s · ln(r/eps)")
ax.plot(lr, slope * lr + intercept, "g:", label=f"fit: {fit_txt}")
if adv_max is not None:
    ax.plot(np.log(r0 / e0), adv_max, "r*", ms=14, label=f"adversarial max, eps = {e0:g}, r = {r0:g}")
ax.set_xlabel("ln(r / eps) [1]")
ax.set_ylabel("T(eps, r) lower bound [s]")
ax.set_title("Settling time against the Floquet prediction")
ax.legend(fontsize=8)
ax = axes[1]
for g, tg in enumerate(per_gen):
    ax.plot(
        np.full(tg.size, g) + np.random.default_rng(g).uniform(-0.2, 0.2, tg.size),
        np.where(np.isfinite(tg), tg, np.nan),
        ".",
        alpha=0.5,
    )
if uni_max is not None:
    ax.axhline(uni_max, color="k", ls=":", label=f"uniform max {uni_max:.1f} s")
ax.axhline(floquet_T(e0, r0), color="k", ls="--", label=f"Floquet {floquet_T(e0, r0):.1f} s")
ax.set_xlabel("generation of the evolution strategy [1]")
ax.set_ylabel("hitting time [s]")
ax.set_title(f"Adversarial search on |x^(0)| = {r0:g}, eps = {e0:g}")
ax.legend(fontsize=8)
for a in axes:
    a.grid(True, alpha=0.3)
fig.tight_layout()
plt.show()

# %% [markdown]
# ## 4. The survival curve
#
# P(tau > t): the fraction of initial conditions not yet in the eps-ball at time t, the Kaplan-Meier
# estimate with its 95% pointwise band (a trajectory not converged within tf is censored there).
# The quantiles q < 1 carry 95% order-statistic intervals; the maximum carries none (the sample
# maximum only bounds T from below), but the sample size bounds the share of initial conditions
# beyond it. On a log scale an exponential tail is a straight line.

# %%
surv = base if N_SURV == N else rsjax.settle(e0, r0, count=N_SURV, seed=SEED + 1, params=p, tf=TF, dt=DT)
t_show = min(TF, 1.15 * max(s.T_estimate for s in (surv, *settles.values()) if s.T_estimate is not None))
tgrid = np.linspace(0, t_show, 601)
fig, axes = plt.subplots(1, 2, figsize=(13, 4.5))
ax = axes[0]
km = surv.survival_curve
assert km is not None  # settle() always gives its Kaplan-Meier curve
ax.step(km["t"], km["S"], where="post", label=f"Kaplan-Meier, {surv.samples} samples")
ax.fill_between(km["t"], km["lo"], km["hi"], step="post", alpha=0.3, label="95% pointwise band")
for q, v in surv.quantiles.items():
    if float(q) < 1 and None not in (v["value"], v["ci_low"], v["ci_high"]):
        ax.axvspan(v["ci_low"], v["ci_high"], color="gray", alpha=0.2)
        ax.axvline(v["value"], color="gray", lw=0.8)
        ax.text(v["value"], 1.02, f"q{float(q):g}", fontsize=7, ha="center")
if surv.T_estimate is not None:
    ax.axvline(surv.T_estimate, color="k", lw=1, label="max found (a lower bound of T)")
ax.set_xlim(0, t_show)
ax.axvline(floquet_T(e0, r0), color="k", ls="--", label="Floquet prediction")
ax.set_xlabel("t [s]")
ax.set_ylabel("P(tau > t) [1]")
ax.set_title(f"Survival, eps = {e0:g}, |x^(0)| <= {r0:g} (quantiles, 95% order-statistic CIs)")
ax.legend(fontsize=8)
ax = axes[1]
for (e, r), s in settles.items():
    if r != r0:
        continue
    (line,) = ax.step(tgrid, s.survival(tgrid), where="post", label=f"eps = {e:g}")
    ax.axvline(floquet_T(e, r0), color=line.get_color(), ls="--", lw=0.8)
ax.set_yscale("log")
ax.set_ylim(1.0 / (2 * N), 1.5)
ax.set_xlabel("t [s]")
ax.set_ylabel("P(tau > t) [1] (log scale)")
ax.set_title(f"Survival at r = {r0:g} for each eps (dashed: Floquet prediction)")
ax.legend(fontsize=8)
for a in axes:
    a.grid(True, which="both", alpha=0.3)
fig.tight_layout()
plt.show()
q = {k: v["value"] for k, v in surv.quantiles.items()}
print("hitting-time quantiles [s]:", {k: (None if v is None else round(v, 1)) for k, v in q.items()})
exc = surv.exceedance
assert exc is not None  # given where a draw converged (T_estimate), as the study's runs do
print(
    f"with confidence {exc['confidence']:g}, less than {exc['probability']:.2%} of the initial "
    f"conditions ({surv.measure}) take longer than {exc['threshold']:.1f} s ({exc['samples']} draws)"
)

# %% [markdown]
# ## 5. The paper's initial condition among its peers
#
# Section IV starts at (0, 0, 0, -1, 1), of norm √2. Where does its hitting time fall among initial
# conditions of the same norm (at the paper's eps = 0.05 in the full run)?

# %%
r_paper = float(np.linalg.norm(rsjax.PAPER_X0))
peers = rsjax.sample_ics(N - 1, r_paper, SEED + 2, "sphere")
sol = rsjax.simulate(np.vstack([rsjax.PAPER_X0, peers]), p0, tf=TF, dt=DT)
t_paper = float(sol.hitting_time[0])
peer_t = sol.hitting_time[1:]
slower = float(np.mean(~np.isfinite(peer_t) | (peer_t > t_paper)))
peer_max = float(np.nanmax(peer_t))
fig, ax = plt.subplots(figsize=(7, 4))
ax.hist(peer_t[np.isfinite(peer_t)], bins=30, label=f"{peer_t.size} random x0 with |x0| = √2")
ax.axvline(t_paper, color="r", lw=2, label=f"paper's x0: {t_paper:.1f} s")
ax.axvline(floquet_T(e0, r_paper), color="k", ls="--", label="Floquet prediction")
ax.set_xlabel("hitting time [s]")
ax.set_ylabel("count [1]")
ax.set_title(f"Hitting times on the sphere |x^(0)| = √2, eps = {e0:g}")
ax.grid(True, alpha=0.3)
ax.legend(fontsize=8)
plt.show()
print(f"paper's x0: {t_paper:.2f} s; {slower:.0%} of its peers take longer; the slowest {peer_max:.1f} s")

# %% [markdown]
# ## Answer

# %% tags=["answer"]
halving = efold * np.log(2.0)
periods = T_lower / T_per
n_sim = sum(s.samples for s in settles.values()) + len(ts) + sol.hitting_time.size
n_nc = (
    sum(round(s.not_converged_fraction * s.samples) for s in settles.values())
    + int(np.isposinf(ts).sum())
    + int(np.sum(~sol.converged))
)
conv_txt = (
    f"all {n_sim} simulated trajectories converged within {TF:g} s"
    if n_nc == 0
    else f"{n_nc} of {n_sim} simulated trajectories did not converge within {TF:g} s"
)
surv_end = surv.T_estimate
fav = "a favourable" if slower > 0.5 else "not a favourable"
display(
    Markdown(
        f"**Answer.** At the paper's parameters {conv_txt}, and "
        f"T({e0:g}, {r0:g}) is at least {T_lower:.1f} s ({periods:.0f} periods of {T_per:g} s; uniform "
        f"sampling {uni_max:.1f} s, adversarial search {adv_max:.1f} s), against a Floquet prediction "
        f"of {floquet_T(e0, r0):.1f} s. Over {len(PAIRS)} pairs (eps, r) with eps in {EPS} and r in {R} "
        f"the sampled worst case grows like "
        f"{fit_txt}, beside the Floquet slope of {efold:.1f} s "
        f"(largest gap {worst_gap:.0%}): T is logarithmic in r/eps, each halving of eps costs about "
        f"{halving:.0f} s. The median hitting time on |x^(0)| <= {r0:g} (eps = {e0:g}) is {q['0.5']:.0f} s, "
        f"{q['0.5'] / T_lower:.0%} of "
        f"the worst case, and the survival curve reaches zero at {surv_end:.0f} s, "
        f"{surv_end / floquet_T(e0, r0):.2f} "
        f"times the Floquet time; from its {exc['samples']} draws, with confidence "
        f"{exc['confidence']:g} less "
        f"than {exc['probability']:.2%} of initial conditions take longer. The paper's initial condition "
        f"(0, 0, 0, -1, 1) converges in {t_paper:.1f} s at eps = {e0:g}, {fav} start: {slower:.0%} of "
        f"initial conditions of the same norm take longer, the slowest {peer_max:.0f} s. "
        f'So "fast" holds in the sense of Theorem 1 and Remark 6, '
        f"exponential convergence (the error contracts by rho = {rho:.4f} per period, so settling time "
        f"grows only like ln(r/eps)), but not in absolute terms: the "
        f"e-folding time is {efold:.1f} s ({efold / T_per:.1f} periods of the virtual trajectory), and "
        f"the worst case near the origin is set by that slowest linear mode, which the Floquet formula "
        f"predicts to within {worst_gap:.0%} without any sampling."
    )
)
