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
# # Study 5: exploring the gains by hand
#
# **Question.** Near the paper's point (18), how do the gains k_u and k_v, the virtual trajectory's
# amplitude M and period T, and the switch radius eps move the hitting times of the regulator
# (16)-(17): their median, their tail, and the worst case found, a lower bound of T(eps, r) of
# Theorem 2? And does the Floquet rate of the linearised error system track the worst case as the
# gains move?

# %%
import math
import os

QUICK = os.environ.get("RSJAX_NOTEBOOK_QUICK") == "1"  # the test suite's small, fast mode
# executed for the docs site (docs/notebooks.py), whose page runs no kernel: the widgets are static
STATIC = os.environ.get("RSJAX_NOTEBOOK_STATIC") == "1"

from IPython.display import Image, Markdown, display

import rsjax

rsjax.enable_compilation_cache()
devices = rsjax.use_all_cores()
ex = rsjax.explore(
    count=64 if QUICK else 256,
    heatmap_num=3 if QUICK else 6,
    heatmap_count=8 if QUICK else 32,
)
ex

# %% [markdown]
# `rsjax.explore()` answers one point at a time, as fast as a slider moves. Each answer is what
# `rsjax.settle` gives for the same settings (the sampled initial conditions, their hitting times
# and statistics), the slowest trajectory with its states kept, and `rsjax.floquet`. The panels:
# the survival curve P(tau > t) with its pointwise band and the largest hitting time found;
# |x^(t)| of the slowest trajectory against eps; its controls as applied (zero once |x^| < eps:
# the switch latches); its contact point's path (the paper's Figure 3). The heatmap beside the
# sliders is the worst case over a coarse (k_u, k_v) grid at the first (M, T, eps, r); a click on
# it moves the gains there. "Settings as code" writes the current point as a Python call and as a
# sweep TOML.
#
# **Live or static.** Under Jupyter or Voilà (`bash scripts/voila.sh`) the explorer above is live:
# move its sliders, and nothing else on the page runs. On the docs site no kernel runs, so the
# widgets cannot appear (the one line above stands for them); there, and only there, a screenshot
# of the live explorer (CI's browser check, after a k_u move), a snapshot of the first answer and
# a scripted sweep of k_u follow.
#
# <!-- docs-image: images/explore.png | The explorer in headless Chromium under Voilà after a k_u move -->

# %%
if STATIC:
    ex.wait(timeout=600)
    assert ex.answer is not None  # wait() returned: the first move is answered and drawn
    n = ex.answer.numbers()
    display(Markdown("The first answer, drawn by the explorer (a static snapshot for this page):"))
    display(Image(ex.panels.value))
    display(
        Markdown(
            f"median {n['median']:.2f} s, q0.9 {n['q90']:.2f} s, worst case "
            + (f"> {n['tf']:g} s" if n["beyond_tf"] > 0 else f"found {n['worst']:.2f} s")
            + f"{' (a near miss)' if n['worst_near_miss'] else ''}; Floquet rho {n['rho']:.5f}, "
            f"e-fold time {n['efold']:.1f} s; not converged by tf: {n['not_converged']:.1%}"
        )
    )

# %% [markdown]
# The answer below is a scripted sweep, made on the docs site only: the moves a user makes with
# the slider, from code, k_u across a decade around the paper's 3 at the paper's k_v, M, T and
# eps. Each `set` is one move; `wait` returns once it is drawn.

# %% tags=["answer"]
if not STATIC:
    print(
        "Live page: move the k_u slider above to see how the median, the worst case found and the "
        "Floquet e-fold time move (the docs site's Study 5 page scripts that sweep instead)."
    )
else:
    rows = []
    for k_u in (1.0, 2.0, 3.0, 5.0) if not QUICK else (2.0, 3.0):
        ex.set(k_u=k_u)
        ex.wait(timeout=600)
        assert ex.answer is not None  # as above, after this move's wait()
        n = ex.answer.numbers()
        rows.append((k_u, n["median"], n["worst"], n["efold"]))
    display(
        Markdown(
            "| k_u | median [s] | worst found [s] | Floquet e-fold time [s] |\n|---|---|---|---|\n"
            # a worst case beyond tf (some draws not converged by then) is no number: "> tf"
            + "\n".join(
                f"| {k:g} | {m:.1f} | {f'{w:.1f}' if math.isfinite(w) else '> tf'} | {e:.1f} |"
                for k, m, w, e in rows
            )
        )
    )
    best = min(rows, key=lambda r: r[2])
    slowest_rate = max(rows, key=lambda r: r[3])
    print(
        f"Moving k_u alone from {rows[0][0]:g} to {rows[-1][0]:g} at the paper's k_v, M, T and eps, "
        f"the worst sampled hitting time ranges from {min(r[2] for r in rows):.1f} s to "
        f"{max(r[2] for r in rows):.1f} s, smallest at k_u = {best[0]:g}, and the median from "
        f"{min(r[1] for r in rows):.1f} s to {max(r[1] for r in rows):.1f} s. The Floquet e-fold "
        f"time is longest at k_u = {slowest_rate[0]:g} ({slowest_rate[3]:.1f} s): "
        + (
            "the slowest local rate and the largest worst case fall at the same k_u"
            if slowest_rate[0] == max(rows, key=lambda r: r[2])[0]
            else "the slowest local rate and the largest worst case fall at different k_u, so "
            "the linearisation alone does not rank these points"
        )
        + f". Every number is the explorer's answer, which is rsjax.settle's for the same settings "
        f"({ex.settings.count} initial conditions)."
    )
    ex.set(k_u=3.0)  # back at the paper's point
