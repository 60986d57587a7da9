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
# # Study 4: gradients of convergence metrics, and tuning that simulation confirms
#
# **Question.** Can we trust derivatives of "how long the regulator takes" with respect to the
# gains and the virtual trajectory (k_u, k_v, M, T)? The hitting time tau of the eps-ball is only
# piecewise smooth: where does its derivative mean something, what replaces it across its jumps,
# and does gradient-based tuning from the paper's point really lower the worst-case hitting time
# that plain simulation measures on initial conditions the tuner never saw?
#
# Tools: `rsjax.metric` builds pure JAX functions of the parameters; `jax.grad` differentiates
# them (tau by the implicit function theorem at the crossing); `rsjax.tune` runs optax and judges
# the result with `rsjax.simulate`.

# %%
import os

QUICK = os.environ.get("RSJAX_NOTEBOOK_QUICK") == "1"  # the test suite's small, fast mode

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Markdown, display

import rsjax

rsjax.use_all_cores()
# rsjax.metric's functions are pure JAX: they compute at the precision of their caller, so this
# study asks JAX for float64 (rsjax's own calls, simulate and tune, use it whatever the setting)
jax.config.update("jax_enable_x64", True)
rsjax.enable_compilation_cache()
X0 = jnp.asarray(rsjax.PAPER_X0)
N_SLICE = 21 if QUICK else 81

# %% [markdown]
# ## 1. tau and the settling surrogate along a slice of M
# Both come from one rollout of the tracking loop on the grid of the paper's dt = 0.01. The
# surrogate is where log|x^(kT)|, joined linearly between period boundaries, crosses log eps.

# %%
f = rsjax.metric(("hitting_time", "settling_surrogate"), T=6.0, tf=300.0, dt=0.01)


def at_M(m):
    return f(rsjax.params(M=m), X0)


ms = jnp.linspace(1.40, 1.60, N_SLICE)
vals = np.asarray(jax.jit(jax.vmap(at_M))(ms))
tau, sur = vals[:, 0], vals[:, 1]
# derivatives by reverse mode at every point of the slice
dvals = np.asarray(jax.jit(jax.vmap(jax.jacrev(at_M)))(ms))
jumps = int(np.sum(np.abs(np.diff(tau)) > 6.0 / 4))

fig, ax = plt.subplots(1, 2, figsize=(11, 4))
ax[0].plot(ms, tau, "o-", ms=3, label="hitting time tau")
ax[0].plot(ms, sur, "-", label="settling surrogate")
ax[0].set_xlabel("M [rad s-1]")
ax[0].set_ylabel("time [s]")
ax[0].set_title(f"tau jumps {jumps} times on this slice; the surrogate does not")
ax[0].legend()
ax[1].plot(ms, dvals[:, 0], "o", ms=3, label="d tau / dM (implicit function)")
ax[1].plot(ms, dvals[:, 1], "-", label="d surrogate / dM")
ax[1].set_xlabel("M [rad s-1]")
ax[1].set_ylabel("derivative [s2 rad-1]")
ax[1].legend()
plt.tight_layout()
plt.show()

# %% [markdown]
# ## 2. Derivatives against central differences, inside smooth pieces
# At each point, central differences at two steps (1e-5 and 5e-6, relative). Where the two agree
# the point is inside a smooth piece and the comparison is meaningful; where they do not, tau is
# next to a jump and no derivative describes it.

# %%
batch = jax.jit(jax.vmap(at_M))  # the compiled slice function, reused at shifted points


def central(rel):
    h = rel * np.maximum(np.abs(np.asarray(ms)), 1.0)
    return (np.asarray(batch(ms + h)) - np.asarray(batch(ms - h))) / (2 * h[:, None])


d1, d2 = central(1e-5), central(5e-6)
smooth = np.all(np.abs(d1 - d2) <= 1e-5 * np.abs(d1), axis=1)
rel_err = np.max(np.abs(dvals - d1) / np.abs(d1), axis=1)
print(f"{'M':>8} {'dtau AD':>12} {'dtau FD':>12} {'dsur AD':>12} {'dsur FD':>12}  smooth  rel.err")
for i in range(0, N_SLICE, max(1, N_SLICE // 10)):
    print(
        f"{float(ms[i]):8.4f} {dvals[i, 0]:12.6f} {d1[i, 0]:12.6f} {dvals[i, 1]:12.4f} "
        f"{d1[i, 1]:12.4f}  {str(bool(smooth[i])):6} {rel_err[i]:.1e}"
    )
inside = int(smooth.sum())
worst_rel = float(rel_err[smooth].max()) if inside else float("nan")
print(f"largest relative error inside smooth pieces: {worst_rel:.1e} over {inside} of {N_SLICE} points")

# %% [markdown]
# ## 3. How far is the surrogate from tau?

# %%
gap = np.abs(sur - tau)
print(
    f"|surrogate - tau| on the slice: median {np.median(gap):.2f} s, max {gap.max():.2f} s "
    f"(the period T is 6 s)"
)

# %% [markdown]
# ## 4. Tuning from the paper's point, judged by plain simulation
# The tuner minimises the soft-max over the training set of the surrogate, with the peak control
# bounded by the paper's own on that set. The verdict is rsjax.simulate's worst hitting time, on
# the training set and on a fresh held-out set.

# %%
N_TRAIN, N_HELD, STEPS = (4, 4, 2) if QUICK else (64, 64, 40)
train = rsjax.sample_ics(N_TRAIN, 1.0, 0, "sphere")
held = rsjax.sample_ics(N_HELD, 1.0, 2024, "sphere")
res = rsjax.tune(
    train,
    rsjax.params(),
    steps=STEPS,
    learning_rate=0.1,
    held_out=held,
    peak_control_bound="initial",
    horizon=60.0 if QUICK else 150.0,
    dt=0.01 if QUICK else 0.02,
)
d = res.to_dict()
print("start:", d["initial"])
print("end:  ", {k: round(v, 4) for k, v in d["final"].items()})
print(
    f"training worst case {d['worst_hitting_time_initial']:.1f} s -> "
    f"{d['worst_hitting_time_final']:.1f} s; held out {d['held_out']['worst_hitting_time_initial']:.1f}"
    f" s -> {d['held_out']['worst_hitting_time_final']:.1f} s"
)
print(
    f"peak control {d['peak_control_initial']:.3f} -> {d['peak_control_final']:.3f} "
    f"(bound {d['peak_control_bound']:.3f})"
)
ax = res.plot()
plt.tight_layout()
plt.show()

# %% [markdown]
# ## Answer

# %% tags=["answer"]
h = d["held_out"]
display(
    Markdown(
        f"**Answer.** The hitting time is a staircase in the parameters: on the slice M in [1.40, 1.60] "
        f"it jumps {jumps} times by about a half-period, so its derivative (the implicit-function value, "
        f"e.g. {dvals[N_SLICE // 2, 0]:.3f} s per unit M at M = {float(ms[N_SLICE // 2]):.2f}) only "
        f"describes the tread of each step. Inside smooth pieces it matches central differences to "
        f"{worst_rel:.0e} (relative, at {inside} of {N_SLICE} points; the others sit next to a jump). "
        f"The settling surrogate has no steps, stays "
        f"within {gap.max():.1f} s of tau here, and its slope ({dvals[N_SLICE // 2, 1]:.0f} s per unit M) "
        f"is the trend of the staircase, which is what an optimiser needs. Tuning on it from the paper's "
        f"point for {STEPS} steps, under the paper's own peak control {d['peak_control_bound']:.2f}, "
        f"moved to k_u = {d['final']['k_u']:.2f}, k_v = {d['final']['k_v']:.2f}, M = {d['final']['M']:.2f}, "
        f"T = {d['final']['T']:.2f}; plain simulation confirms the worst hitting time fell from "
        f"{d['worst_hitting_time_initial']:.0f} s to {d['worst_hitting_time_final']:.0f} s on the "
        f"{N_TRAIN} training initial conditions and from {h['worst_hitting_time_initial']:.0f} s to "
        f"{h['worst_hitting_time_final']:.0f} s on {N_HELD} it never saw, with peak control "
        f"{d['peak_control_final']:.2f}."
    )
)
