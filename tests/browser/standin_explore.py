# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3 (ipykernel)
#     language: python
#     name: python3
# ---

# %% [markdown]
# # A stand-in for the explorer (tests/browser only)
#
# The DOM contract of `rsjax.explore` (tests/browser/test_explore_browser.py) with nothing else:
# the sliders, the status and the numbers, recomputed with `rsjax.settle` on every change. It
# checks the browser pipeline (Voila, Chromium, Selenium) apart from the real app.

# %%
import html
import json

import ipywidgets as w
from IPython.display import display

import rsjax

FIXED = {"seed": 0, "tf": 600.0, "dt": 0.01}
sliders = {
    "k_u": w.FloatLogSlider(value=3.0, base=10, min=-1, max=2, step=0.01, description="k_u"),
    "k_v": w.FloatLogSlider(value=4.0, base=10, min=-1, max=2, step=0.01, description="k_v"),
    "M": w.FloatSlider(value=1.5, min=0.1, max=5.0, step=0.01, description="M"),
    "T": w.FloatSlider(value=6.0, min=1.0, max=20.0, step=0.1, description="T"),
    "eps": w.FloatSlider(value=0.05, min=0.01, max=0.5, step=0.01, description="eps"),
    "radius": w.FloatSlider(value=1.0, min=0.1, max=3.0, step=0.01, description="radius"),
    "count": w.SelectionSlider(options=[2**i for i in range(6, 13)], value=64, description="count"),
}
for name, s in sliders.items():
    s.add_class(f"rsjax-{name}")
status = w.HTML().add_class("rsjax-status")
numbers = w.HTML().add_class("rsjax-numbers")
generation = 0


def show_state(state: str) -> None:
    status.value = (
        f'<span class="rsjax-state" data-state="{state}" data-generation="{generation}">{state}</span>'
    )


def redraw(_=None) -> None:
    global generation
    show_state("busy")
    st = {n: (int(s.value) if n == "count" else float(s.value)) for n, s in sliders.items()} | FIXED
    p = rsjax.params(k_u=st["k_u"], k_v=st["k_v"], M=st["M"], T=st["T"])
    res = rsjax.settle(
        st["eps"],
        st["radius"],
        count=st["count"],
        seed=st["seed"],
        params=p,
        tf=st["tf"],
        dt=st["dt"],
        verify=False,
    )
    q = res.quantiles  # keyed by str(q)
    nan = float("nan")
    values = {
        "median": nan if q["0.5"]["value"] is None else q["0.5"]["value"],
        "q90": nan if q["0.9"]["value"] is None else q["0.9"]["value"],
        "worst": nan if res.T_estimate is None else res.T_estimate,
        "rho": nan,
        "efold": nan,
        "not_converged": res.not_converged_fraction,
    }
    rows = "".join(
        f'<tr><th>{n}</th><td class="rsjax-value" data-name="{n}" data-value="{v!r}">{v:.4g}</td></tr>'
        for n, v in values.items()
    )
    numbers.value = (
        f"<table>{rows}</table>"
        f"<div class=\"rsjax-settings\" data-json='{html.escape(json.dumps(st), quote=False)}'></div>"
    )
    generation += 1
    show_state("ready")


for s in sliders.values():
    s.observe(redraw, names="value")
redraw()
display(w.VBox([*sliders.values(), status, numbers]).add_class("rsjax-explorer"))
