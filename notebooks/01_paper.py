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
# # Study 1: the paper, reproduced and explained
#
# **Question.** Does rsjax reproduce Section IV of Lee & Lin, "Fast Regulation of the Rolling
# Sphere: A Motion Planning Approach" (initial condition (0, 0, 0, -1, 1), the values (18),
# Figures 1-3)? Which typos of the printed text does it have to correct, and what goes wrong if one
# takes them literally? And how do the Lyapunov function V(t) and the period samples |x^(kT)|
# decay: at the rate that the Floquet analysis of Theorem 1's linearisation predicts?
#
# Everything below uses the public API only (`import rsjax`); every number is computed here.

# %%
import os

QUICK = os.environ.get("RSJAX_NOTEBOOK_QUICK") == "1"  # the test suite's small, fast mode

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Markdown, display

import rsjax

rsjax.use_all_cores()  # one XLA CPU device per core, before any JAX work
rsjax.enable_compilation_cache()  # compiled engines persist across sessions ($RSJAX_CACHE_DIR)

p = rsjax.params()  # the paper's (18): k_u = 3, k_v = 4, M = 1.5, T = 6, eps = 0.05
x0 = np.asarray(rsjax.PAPER_X0)
TF, STORE = 200.0, 5  # horizon [s]; keep every 5th step (dt = 0.01 s) for the figures
print(p, x0, f"QUICK={QUICK}")

# %% [markdown]
# ## 1. Section IV: the hitting time and Figures 1-3
#
# `rsjax.simulate` integrates the closed loop (1) + (16)-(17) with RK4 at dt = 0.01 s and locates
# the first instant with |x^| < eps inside the step.

# %%
sol = rsjax.simulate(x0, p, tf=TF, dt=0.01, options=rsjax.Options(store_every=STORE))
t_hit = float(sol.hitting_time)
summary = {
    "status": str(sol.status_names),
    "hitting time [s]": t_hit,
    "periods to converge": t_hit / float(p.T),
    "final state": np.round(sol.final_state, 4).tolist(),
    "|x^| at the end": float(np.linalg.norm(sol.final_state)),
    "peak |u| [rad s-1]": float(sol.peak_u),
    "peak |v| [rad s-1]": float(sol.peak_v),
    "effort ∫u²+v² dt": float(sol.effort),
}
for k, v in summary.items():
    print(f"{k:>22}: {v}")

# %%
t, st = sol.times, sol.states
assert t is not None and st is not None  # stored: Options(store_every=STORE)
norm = np.linalg.norm(st, axis=-1)
fig, axes = plt.subplots(2, 2, figsize=(12, 8))
sol.plot("state", ax=axes[0, 0])
axes[0, 0].set_ylabel("state x, y, z1, z2, z3 [1] (x, y in sphere radii)")
sol.plot("controls", ax=axes[0, 1])
sol.plot("path", ax=axes[1, 0])
axes[1, 0].set_xlabel("x [1] (sphere radii)")
axes[1, 0].set_ylabel("y [1] (sphere radii)")
ax = axes[1, 1]
ax.semilogy(t, norm, label="|x^(t)|")
ax.axhline(float(p.eps), color="r", ls="--", label=f"eps = {float(p.eps):g}")
ax.axvline(t_hit, color="k", ls=":", label=f"hit {t_hit:.2f} s")
ax.set_xlabel("t [s]")
ax.set_ylabel("|x^(t)| [1]")
ax.set_title("Norm of the state")
ax.grid(True, which="both", alpha=0.3)
ax.legend()
fig.tight_layout()
plt.show()

# %% [markdown]
# The state is frozen from the hitting time on: (1) is driftless and (16)-(17) switch both
# controls off, so the period samples after the hit all equal the final norm.

# %%
after = sol.period_norms[(np.arange(1, sol.period_norms.size + 1) * float(p.T)) > t_hit]
after = after[np.isfinite(after)]
frozen_spread = float(np.ptp(after)) if after.size else float("nan")
print(f"{after.size} period samples after the hit; their spread: {frozen_spread:.2e}")

# %% [markdown]
# ## 2. The errata, shown numerically
#
# `docs/errata.md` lists five typos. Four are checked here by computation.
#
# ### (9) and (12): the tracking error is x - x_r, the bracket z1 + x z2 + y z3
#
# With x~ = (x - x_r, y - y_r, z1, z2, z3) the appendix's (A1) holds:
# dV/dt = -k_u x_e² - k_v [y_e + x(z1 + x z2 + y z3)]² along the tracking loop (13)-(14).
# We differentiate V = |x~|²/2 by automatic differentiation (time and state) at random states and
# times, and compare with (A1). A sign slip in the error, x + x_r, breaks the identity and V is no
# longer a Lyapunov function.

# %%
rng = np.random.default_rng(0)
n_chk = 200 if QUICK else 2000
S = rng.normal(size=(n_chk, 5))
Ts = rng.uniform(0, 3 * float(p.T), size=n_chk)


def f_tracking(t, s):
    ref = rsjax.reference_values(rsjax.PAPER, t, p.M, p.T)
    u, v = rsjax.tracking_law(rsjax.State(*s), ref, p.k_u, p.k_v)
    return jnp.stack(list(rsjax.vector_field(rsjax.State(*s), u, v)))


def V_corrected(t, s):
    return rsjax.lyapunov(rsjax.State(*s), rsjax.reference_values(rsjax.PAPER, t, p.M, p.T))


def V_sign_slip(t, s):  # x_e = x + x_r, y_e = y + y_r
    ref = rsjax.reference_values(rsjax.PAPER, t, p.M, p.T)
    return 0.5 * ((s[0] + ref.x_r) ** 2 + (s[1] + ref.y_r) ** 2 + s[2] ** 2 + s[3] ** 2 + s[4] ** 2)


def dVdt(V):
    def g(t, s):
        dt_, ds_ = jax.grad(V, argnums=(0, 1))(t, s)
        return dt_ + ds_ @ f_tracking(t, s)

    return jax.jit(jax.vmap(g))


def A1(t, s):
    ref = rsjax.reference_values(rsjax.PAPER, t, p.M, p.T)
    st_ = rsjax.State(*s)
    e = rsjax.tracking_error(st_, ref)
    return -p.k_u * e.x**2 - p.k_v * (e.y + st_.x * rsjax.bracket(st_)) ** 2


a1 = np.asarray(jax.vmap(A1)(Ts, S))
d_ok = np.asarray(dVdt(V_corrected)(Ts, S))
d_bad = np.asarray(dVdt(V_sign_slip)(Ts, S))
err9 = float(np.max(np.abs(d_ok - a1)))
bad_pos = float(np.mean(d_bad > 0))
print(f"corrected (9): max |dV/dt - (A1)| = {err9:.2e} over {n_chk} points; max dV/dt = {d_ok.max():.2e}")
print(
    f"sign slip:     max |dV/dt - (A1)| = {np.max(np.abs(d_bad - a1)):.2e}; "
    f"dV/dt > 0 at {bad_pos:.0%} of the points"
)

# %% [markdown]
# ### (16): the switch is on |x^|, not on |x|
#
# As printed, (16) switches u off when |x| < eps while (17) switches v off on |x^| < eps. We
# integrate both readings with the same hand-written RK4 loop (dt = 0.01 s) from the paper's
# initial condition: the corrected one uses `rsjax.regulator`, the printed one replaces its u by
# the tracking law gated on |x|.


# %%
def rhs(t, s, printed):
    ref = rsjax.reference_values(rsjax.PAPER, t, p.M, p.T)
    u, v = rsjax.regulator(s, ref, p.k_u, p.k_v, p.eps)
    if printed:
        u_track, _ = rsjax.tracking_law(s, ref, p.k_u, p.k_v)
        u = jnp.where(jnp.abs(s.x) >= p.eps, u_track, 0.0)
    return rsjax.vector_field(s, u, v)


def rk4_norms(printed, tf, h=0.01):
    def axpy(s, k, c):
        return rsjax.State(*(a + c * b for a, b in zip(s, k)))

    def body(s, i):
        t0 = i * h
        k1 = rhs(t0, s, printed)
        k2 = rhs(t0 + h / 2, axpy(s, k1, h / 2), printed)
        k3 = rhs(t0 + h / 2, axpy(s, k2, h / 2), printed)
        k4 = rhs(t0 + h, axpy(s, k3, h), printed)
        s = rsjax.State(*(a + h / 6 * (b + 2 * c + 2 * d + e) for a, b, c, d, e in zip(s, k1, k2, k3, k4)))
        return s, jnp.sqrt(rsjax.norm2(s))

    s0 = rsjax.State(*(jnp.float64(v) for v in x0))
    return jax.lax.scan(body, s0, jnp.arange(round(tf / h)))


run = jax.jit(rk4_norms, static_argnums=(0, 1))
tf_sw = 150.0 if QUICK else TF
res = {}
for printed in (False, True):
    s_end, norms = run(printed, tf_sw)
    norms = np.asarray(norms)
    inside = norms < float(p.eps)
    res[printed] = {
        "norms": norms,
        "end": np.asarray(s_end),
        "hit": (np.argmax(inside) + 1) * 0.01 if inside.any() else None,
    }
hand_hit = res[False]["hit"]
stuck = res[True]["end"]
print(f"corrected switch: enters the ball at {hand_hit:.2f} s (rsjax.simulate: {t_hit:.4f} s)")
print(
    f"printed switch:   min |x^| over {tf_sw:g} s = {res[True]['norms'].min():.4f}, "
    f"final state {np.round(stuck, 6).tolist()}"
)

# %%
tt = np.arange(1, res[False]["norms"].size + 1) * 0.01
fig, ax = plt.subplots(figsize=(8, 4))
ax.semilogy(tt, res[False]["norms"], label="switch on |x^| (corrected, rsjax.regulator)")
ax.semilogy(tt, res[True]["norms"], label="switch on |x| (as printed in (16))")
ax.axhline(float(p.eps), color="r", ls="--", label="eps")
ax.set_xlabel("t [s]")
ax.set_ylabel("|x^(t)| [1]")
ax.set_title("The two readings of the switch in (16)")
ax.grid(True, which="both", alpha=0.3)
ax.legend()
plt.show()

# %% [markdown]
# As printed, the paper's own initial condition has x = 0 < eps, so u = 0 from the start, x stays
# 0, and then z1' = x v, z2' = x² v, z3' = x y v all vanish: the state is stuck far from the
# ball. The corrected switch reaches the ball at the hitting time rsjax reports (to the step).
#
# ### Section III: x_r(kT) = 0 for integer k only

# %%
k_int = np.arange(0, 6, dtype=float)
r_int = rsjax.reference_values(rsjax.PAPER, jnp.asarray(k_int * float(p.T)), p.M, p.T)
r_qtr = rsjax.reference_values(rsjax.PAPER, jnp.asarray((k_int + 0.25) * float(p.T)), p.M, p.T)
xr_int = float(np.max(np.abs(np.asarray(r_int.x_r))) + np.max(np.abs(np.asarray(r_int.y_r))))
xr_qtr = float(np.min(np.abs(np.asarray(r_qtr.x_r))))
print(f"max |x_r(kT)| + |y_r(kT)|, k = 0..5: {xr_int:.2e};  min |x_r((k + 1/4) T)|: {xr_qtr:.4f}")

# %% [markdown]
# ### Remark 2: the change of coordinates to the nilpotent approximation
#
# As printed, (x, y, z1, z2, z3) = (zh2, zh1, zh3, 2(zh3 + zh2 zh3), zh4 + zh3 zh1 + zh3³/6) never
# uses zh5: its Jacobian is singular everywhere, so it is no change of coordinates. rsjax's reading
# (`rsjax.from_nilpotent`, `rsjax.to_nilpotent`) is invertible, and it carries the nilpotent
# system onto (1) with (v, u) = (w1, w2).


# %%
def printed_map(z):
    z1, z2, z3, z4, _ = z  # zh5 never appears
    return jnp.stack([z2, z1, z3, 2 * (z3 + z2 * z3), z4 + z3 * z1 + z3**3 / 6])


def rsjax_map(z):
    return jnp.stack(list(rsjax.from_nilpotent(tuple(z))))


def remark2_checks(z, w):
    J_printed, J_rsjax = jax.jacfwd(printed_map)(z), jax.jacfwd(rsjax_map)(z)
    back = jnp.stack(list(rsjax.to_nilpotent(rsjax.from_nilpotent(tuple(z)))))
    zdot = jnp.stack(list(rsjax.nilpotent_vector_field(tuple(z), w[0], w[1])))
    pushed = J_rsjax @ zdot  # d/dt of (x, y, z1, z2, z3)
    target = jnp.stack(list(rsjax.vector_field(rsjax.from_nilpotent(tuple(z)), w[1], w[0])))
    return (
        J_printed,
        jnp.abs(jnp.linalg.det(J_printed)),
        jnp.abs(jnp.linalg.det(J_rsjax)),
        jnp.max(jnp.abs(back - z)),
        jnp.max(jnp.abs(pushed - target)),
    )


Z, W = rng.normal(size=(n_chk, 5)), rng.normal(size=(n_chk, 2))
J_printed, det_printed, det_rsjax, rt, pf = map(np.asarray, jax.jit(jax.vmap(remark2_checks))(Z, W))
rank_printed = int(np.max(np.linalg.matrix_rank(J_printed)))
roundtrip, push = float(rt.max()), float(pf.max())
print(f"printed map: max |det J| = {det_printed.max():.1e}, rank of J <= {rank_printed}")
print(
    f"rsjax map:   min |det J| = {det_rsjax.min():.3f}; round trip error {roundtrip:.1e}; "
    f"pushed-forward field vs (1): {push:.1e}"
)

# %% [markdown]
# ## 3. The decay of V(t) and of |x^(kT)|, against the Floquet rate
#
# Theorem 1 makes V = |x~|²/2 non-increasing, and its linearisation is locally exponentially
# stable. The Floquet multipliers of the linearised error system over one period give the
# asymptotic contraction per period, rho = max |multiplier|. Since x_r(kT) = y_r(kT) = 0 (15),
# |x^(kT)| = |x~(kT)|: the period samples are the error itself.

# %%
fl = rsjax.floquet(p)
mult = np.abs(np.asarray(fl.multipliers))
rho, efold = float(fl.spectral_radius), float(fl.efold_time)
print("|Floquet multipliers|:", np.round(mult, 6))
print(f"rho = {rho:.6f} per period of {float(p.T):g} s, e-folding time {efold:.1f} s")

# %%
ref_t = rsjax.reference_values(rsjax.PAPER, jnp.asarray(t), p.M, p.T)
V = np.asarray(rsjax.lyapunov(rsjax.State(*np.moveaxis(st, -1, 0)), ref_t))
before = t <= t_hit
V_rise = float(np.max(np.diff(V[before])))  # Theorem 1: never positive beyond rounding
K = np.arange(1, sol.period_norms.size + 1)
pn = sol.period_norms
kk = K[K * float(p.T) < t_hit]  # the periods completed before the hit
ratio = pn[kk[1:] - 1] / pn[kk[:-1] - 1]  # contraction over each period
late = ratio[-5:]
late_rate = float(np.exp(np.mean(np.log(late))))
early_rate = float(np.exp(np.mean(np.log(ratio[:5]))))
print(
    f"V(0) = {V[0]:.4f}, V at the hit = {V[before][-1]:.2e}, largest change of V between stored "
    f"samples {V_rise:.1e} (a rise would be positive)"
)
print(
    f"contraction per period: first 5 periods {early_rate:.4f}, last 5 before the hit "
    f"{late_rate:.4f}; Floquet rho = {rho:.4f}, second multiplier {mult[1]:.4f}"
)

# %%
fig, axes = plt.subplots(1, 3, figsize=(16, 4.2))
ax = axes[0]
ax.semilogy(t[before], V[before], label="V(t) = |x~|²/2")
ax.semilogy(
    t[before],
    V[before][-1] * np.exp(-2 * (t[before] - t[before][-1]) / efold),
    "--",
    label=f"slope of exp(-2t / {efold:.0f} s) (Floquet rate)",
)
ax.set_xlabel("t [s]")
ax.set_ylabel("V [1]")
ax.set_title("Lyapunov function until the hit")
ax.legend()
ax = axes[1]
ax.semilogy(kk * float(p.T), pn[kk - 1], "o-", label="|x^(kT)|")
anchor = kk[-1]
ax.semilogy(
    kk * float(p.T), pn[anchor - 1] * rho ** (kk - anchor), "--", label=f"slope of rho^k, rho = {rho:.4f}"
)
ax.semilogy(
    kk * float(p.T), pn[0] * mult[1] ** (kk - 1), ":", label=f"slope of the 2nd multiplier {mult[1]:.3f}"
)
ax.axhline(float(p.eps), color="r", lw=0.8, label="eps")
ax.set_xlabel("t = kT [s]")
ax.set_ylabel("|x^(kT)| [1]")
ax.set_title("Period samples")
ax.legend(fontsize=8)
ax = axes[2]
ax.plot(kk[1:], ratio, "o-", label="|x^(kT)| / |x^((k-1)T)|")
ax.axhline(rho, color="k", ls="--", label="rho (slowest mode)")
ax.axhline(mult[1], color="gray", ls=":", label="2nd multiplier")
ax.set_xlabel("period k [1]")
ax.set_ylabel("contraction per period [1]")
ax.set_title("Per-period contraction")
ax.legend(fontsize=8)
for a in axes:
    a.grid(True, which="both", alpha=0.3)
fig.tight_layout()
plt.show()

# %% [markdown]
# ## Answer

# %% tags=["answer"]
faster = "faster than" if early_rate < rho else "no faster than"
v_word = "never rises" if V_rise <= 1e-9 else "rises (numerically)"
display(
    Markdown(
        f"**Answer.** Yes: at the paper's point rsjax enters the ball |x^| < {float(p.eps):g} at "
        f"t = {t_hit:.3f} s ({t_hit / float(p.T):.1f} periods of T = {float(p.T):g} s; peak |u| = "
        f"{float(sol.peak_u):.3f}, peak |v| = {float(sol.peak_v):.3f}), and stays frozen there (spread "
        f"of the later period samples {frozen_spread:.0e}); Figures 1-3 are drawn above. The "
        f"corrections are forced by computation: with x_e = x - x_r and the bracket z1 + x z2 + y z3, "
        f"dV/dt equals (A1) to {err9:.0e}, while a sign slip makes dV/dt > 0 at {bad_pos:.0%} of random "
        f"points; with the switch of (16) on |x| as printed, the paper's own initial condition never "
        f"moves (min |x^| = {res[True]['norms'].min():.3f} over {tf_sw:g} s), while the switch on |x^| "
        f"hits at {hand_hit:.2f} s; x_r(kT) vanishes for integer k only ({xr_int:.0e} against "
        f"{xr_qtr:.3f} at k + 1/4); Remark 2's printed map has rank {rank_printed} (det = 0) where "
        f"rsjax's reading is invertible (round trip {roundtrip:.0e}) and carries the nilpotent system "
        f"onto (1) to {push:.0e}. V(t) {v_word} (largest change between stored samples {V_rise:.0e}) "
        f"and |x^(kT)| falls "
        f"{faster} the Floquet rate at first ({early_rate:.3f} per period over the first five periods; "
        f"rho = {rho:.4f}, second multiplier {mult[1]:.3f}), then its contraction tends to "
        f"{late_rate:.4f} over the last five periods before the hit, {abs(late_rate - rho) / rho:.1%} "
        f"from rho: the slowest Floquet mode, with an e-folding time of {efold:.1f} s, governs the end "
        f"of the approach."
    )
)
