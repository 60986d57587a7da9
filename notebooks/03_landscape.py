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
# # Study 3: the landscape of the worst-case hitting time
#
# **Question.** How does the worst-case hitting time of the eps-ball depend on the gains
# (k_u, k_v) and on the virtual trajectory's amplitude and period (M, T)? Where does the paper's
# point (18), k_u = 3, k_v = 4, M = 1.5, T = 6, sit in these maps; which point is best; and what
# changes when the peak control max(|u|, |v|) may not exceed what the paper's own point needs?
#
# Each map is a `rsjax.landscape` over a grid built here, with every grid point evaluated on the
# same seeded initial conditions. The worst case over those initial conditions is a lower bound of
# T(eps, r) of Theorem 2 (inf where some initial condition did not converge within tf).

# %%
import os
from typing import Any

QUICK = os.environ.get("RSJAX_NOTEBOOK_QUICK") == "1"  # the test suite's small, fast mode

import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Markdown, display

import rsjax

rsjax.use_all_cores()
rsjax.enable_compilation_cache()

PAPER = dict(rsjax.PAPER_VALUES)  # k_u, k_v, M, T, eps of (18)
if QUICK:  # a smoke test: 3 x 3 grids, 4 initial conditions of radius 0.5, a coarser step
    KU, KV = [1.5, 3.0, 6.0], [2.0, 4.0, 8.0]
    MS, TS = [1.5, 2.25, 3.0], [4.5, 6.0, 7.5]
    N_IC, RADIUS, TF, DT, FLOQUET = 4, 0.5, 600.0, 0.02, False
else:  # the shipped sweeps' ranges (sweeps/kukv_plane.toml, sweeps/MT_plane.toml), paper point added
    KU = sorted({*np.round(np.geomspace(0.5, 12.0, 7), 3).tolist(), PAPER["k_u"]})
    KV = sorted({*np.round(np.geomspace(0.5, 12.0, 7), 3).tolist(), PAPER["k_v"]})
    MS, TS = np.linspace(0.5, 3.0, 6).tolist(), np.linspace(3.0, 8.0, 6).tolist()
    N_IC, RADIUS, TF, DT, FLOQUET = 32, 1.0, 600.0, 0.01, True
print(f"QUICK={QUICK}: k_u {KU}, k_v {KV}, M {MS}, T {TS}; {N_IC} initial conditions on |x^| = {RADIUS:g}")

# %% [markdown]
# ## 1. The two sweeps
#
# Each map is one call of `rsjax.landscape`, which builds the same configuration a sweep TOML would
# (the keys are those of the docs' sweep configuration page) and runs it in memory: nothing is
# written. It returns a `rsjax.Landscape`: the Dataset, its best point and a summary.

# %%
common: dict[str, Any] = dict(
    count=N_IC, radius=RADIUS, seed=0, eps=PAPER["eps"], tf=TF, dt=DT, floquet=FLOQUET
)
land_kukv = rsjax.landscape(k_u=KU, k_v=KV, M=PAPER["M"], T=PAPER["T"], **common)
land_MT = rsjax.landscape(k_u=PAPER["k_u"], k_v=PAPER["k_v"], M=MS, T=TS, **common)
ds_kukv, ds_MT = land_kukv.dataset, land_MT.dataset
land_kukv  # its repr: the grid, the best point and its statistics, as `rsjax sweep` prints

# %%
for name, ds in (("(k_u, k_v)", ds_kukv), ("(M, T)", ds_MT)):
    print(
        f"{name}: {ds.sizes['ic']} initial conditions x {ds['hitting_time_max'].size} grid points, "
        f"simulation {ds.attrs['elapsed_s']:.1f} s; converged fraction "
        f"{float(ds['converged_fraction'].mean()):.1%}"
    )

# %% [markdown]
# ## 2. The maps, with the paper's point starred


# %%
def plane(ds, a, b, var):
    """The 2-D slice of ``var`` with b along rows and a along columns."""
    return ds[var].squeeze().transpose(b, a).values


def heat(ds, a, b, var, ax, label, fmt="{:.0f}"):
    vals = plane(ds, a, b, var)
    shown = np.where(np.isfinite(vals), vals, np.nan)
    im = ax.pcolormesh(ds[a].values, ds[b].values, shown, shading="nearest", cmap="viridis_r")
    plt.colorbar(im, ax=ax, label=label)
    for j, yv in enumerate(ds[b].values):
        for i, xv in enumerate(ds[a].values):
            finite = np.isfinite(vals[j, i])
            txt = fmt.format(vals[j, i]) if finite else "inf"
            dark = finite and im.norm(vals[j, i]) > 0.5  # viridis_r: large values are dark
            ax.text(xv, yv, txt, ha="center", va="center", fontsize=7, color="w" if dark else "k")
    ax.plot(PAPER[a], PAPER[b], "*", ms=22, mfc="none", mec="r", mew=1.5, label="paper (18)")
    for name, setter in ((a, ax.set_xscale), (b, ax.set_yscale)):
        v = ds[name].values
        if v.max() / v.min() >= 10:
            setter("log")
    # the dataset carries its units (CF attributes): label from them
    ax.set_xlabel(f"{a} [{ds[a].attrs['units']}]")
    ax.set_ylabel(f"{b} [{ds[b].attrs['units']}]")
    ax.legend(loc="upper right", fontsize=8)


panels = [
    ("hitting_time_max", "worst-case hitting time [s] (inf: not all converged)", "{:.0f}"),
    ("peak_control_max", "peak control max(|u|, |v|) [rad s-1]", "{:.2f}"),
]
if FLOQUET:
    panels.append(("efold_time", "Floquet e-folding time T/ln(1/rho) [s]", "{:.0f}"))
for ds, (a, b) in ((ds_kukv, ("k_u", "k_v")), (ds_MT, ("M", "T"))):
    fig, axes = plt.subplots(1, len(panels), figsize=(6.2 * len(panels), 5))
    for ax, (var, label, fmt) in zip(axes, panels):
        heat(ds, a, b, var, ax, label, fmt)
        ax.set_title(f"{var} over ({a}, {b})")
    fig.tight_layout()
    plt.show()

# %% [markdown]
# ## 3. Where the paper's point sits, and the best point with and without a bound on the peak control
#
# The bound is the paper's own peak control: `peak_control_max` at the paper's grid point, the
# largest max(|u|, |v|) its design needs on these same initial conditions.


# %%
def at_paper(ds, var):
    return float(ds[var].sel({k: PAPER[k] for k in ("k_u", "k_v", "M", "T")}, method="nearest"))


def analyse(ds, label):
    worst = ds["hitting_time_max"].values.ravel()
    t_paper = at_paper(ds, "hitting_time_max")
    bound = at_paper(ds, "peak_control_max")
    free = rsjax.best_point(ds)
    capped = rsjax.best_point(ds, peak_control_bound=bound)
    out = {
        "label": label,
        "t_paper": t_paper,
        "bound": bound,
        "free": free,
        "capped": capped,
        "rank": int(np.sum(worst < t_paper)) + 1,
        "n": worst.size,
        "n_feasible": int(np.sum(ds["peak_control_max"].values <= bound)),
        "n_inf": int(np.sum(np.isposinf(worst))),
    }
    if FLOQUET:
        fin = np.isfinite(worst) & np.isfinite(ds["efold_time"].values.ravel())
        out["corr"] = float(np.corrcoef(worst[fin], ds["efold_time"].values.ravel()[fin])[0, 1])
    return out


def describe(point):
    if not point["found"]:
        return "none found"
    prm = ", ".join(f"{k} = {v:g}" for k, v in point["params"].items())
    s = f"{prm}: {point['hitting_time_max']:.1f} s, peak control {point['peak_control_max']:.2f}"
    if point.get("runner_up") is not None:
        # the worst case over a few ICs is a lower bound; the q0.9 intervals say whether the
        # best point can be told apart from the runner-up at all
        s += (
            f" (a sample maximum: with 95% confidence less than {point['exceedance']:.0%} of initial "
            f"conditions exceed it; its q0.9 interval "
            f"{'overlaps' if point['overlaps_runner_up'] else 'does not overlap'} the runner-up's)"
        )
    return s


results = [analyse(ds_kukv, "(k_u, k_v)"), analyse(ds_MT, "(M, T)")]
for r in results:
    print(
        f"{r['label']}: paper {r['t_paper']:.1f} s (rank {r['rank']} of {r['n']}, {r['n_inf']} "
        f"points with a non-converged initial condition), paper's peak control {r['bound']:.3f}"
    )
    print(f"   best, no bound:   {describe(r['free'])}")
    print(f"   best, peak <= {r['bound']:.3f} ({r['n_feasible']} feasible points): {describe(r['capped'])}")
    if "corr" in r:
        print(f"   correlation of worst-case hitting time with the Floquet e-folding time: {r['corr']:.3f}")

# %% [markdown]
# The trade-off: every grid point of both maps by its peak control and its worst-case hitting time.
# The bound cuts the plane at the paper's peak control; the best point under it is the lowest point
# left of the line.

# %%
fig, ax = plt.subplots(figsize=(8, 5))
for ds, r, mk in ((ds_kukv, results[0], "o"), (ds_MT, results[1], "s")):
    w = ds["hitting_time_max"].values.ravel()
    pk = ds["peak_control_max"].values.ravel()
    fin = np.isfinite(w)
    ax.scatter(pk[fin], w[fin], marker=mk, alpha=0.7, label=f"{r['label']} grid points")
    for key, c in (("free", "g"), ("capped", "m")):
        if r[key]["found"]:
            ax.plot(
                r[key]["peak_control_max"], r[key]["hitting_time_max"], mk, ms=13, mfc="none", mec=c, mew=2
            )
    ax.axvline(r["bound"], color="gray", ls=":", lw=1)
ax.plot(results[0]["bound"], results[0]["t_paper"], "r*", ms=16, mec="k", label="paper (18)")
ax.plot([], [], "o", mfc="none", mec="g", mew=2, label="best, no bound")
ax.plot([], [], "o", mfc="none", mec="m", mew=2, label="best, peak control <= paper's")
ax.set_xlabel("peak control max(|u|, |v|) over the initial conditions [rad s-1]")
ax.set_ylabel("worst-case hitting time [s]")
ax.set_title("Speed against control effort (dotted: the paper's peak control)")
ax.grid(True, alpha=0.3)
ax.legend(fontsize=8)
plt.show()

# %% [markdown]
# ## Answer


# %% tags=["answer"]
def sentence(r):
    f, c = r["free"], r["capped"]
    s = (
        f"in the {r['label']} map the paper's point needs {r['t_paper']:.1f} s in the worst case "
        f"(rank {r['rank']} of {r['n']} grid points); the best point without a bound is "
        f"{describe(f)}"
    )
    if f["found"]:
        s += f" ({r['t_paper'] / f['hitting_time_max']:.2f}x faster than the paper's point)"
    if f["found"] and f["peak_control_max"] <= r["bound"]:
        s += (
            f", and it already keeps the peak control within the paper's {r['bound']:.2f}, so the "
            f"bound does not bind there"
        )
    else:
        s += (
            f"; the paper's peak control {r['bound']:.2f} as a bound rules out "
            f"{r['n'] - r['n_feasible']} of the {r['n']} points, this one included, and leaves "
            f"{describe(c)}"
        )
        if c["found"]:
            s += f" ({r['t_paper'] / c['hitting_time_max']:.2f}x faster)"
    return s


def speedup(r, key):
    return r["t_paper"] / r[key]["hitting_time_max"] if r[key]["found"] else 1.0


lever = max(results, key=lambda r: speedup(r, "free"))
other = min(results, key=lambda r: speedup(r, "free"))
corr = [r for r in results if "corr" in r]
corr_txt = (
    ""
    if not corr
    else " Across the maps the worst-case hitting time follows the Floquet e-folding time "
    "(correlation " + ", ".join(f"{r['corr']:.3f} over {r['label']}" for r in corr) + "): the "
    "slowest linear mode sets the worst case."
)
display(
    Markdown(
        f"**Answer.** On {N_IC} initial conditions with |x^(0)| = {RADIUS:g} and eps = {PAPER['eps']:g}: "
        f"{sentence(results[0])}; {sentence(results[1])}. The larger lever is the {lever['label']} plane "
        f"(up to {speedup(lever, 'free'):.2f}x without a bound and {speedup(lever, 'capped'):.2f}x with "
        f"it, against {speedup(other, 'free'):.2f}x in the {other['label']} plane)." + corr_txt
    )
)
