"""The HTML of the explorer page's parts, from what they show: the status line, the table of
numbers and the copy buttons. Each part carries CSS classes and data attributes that a browser test
reads (tests/browser): ``rsjax-state`` with ``data-state`` and ``data-generation``, each number a
``rsjax-value`` with ``data-name`` and ``data-value`` (the float's repr), ``rsjax-settings`` with
the settings as JSON in ``data-json``."""

from __future__ import annotations

import html
import math

from ._answer import Answer
from ._settings import Settings

NUMBERS = (
    ("median", "median hitting time", "s"),
    ("q90", "q0.9 hitting time", "s"),
    ("worst", "worst case (T(eps, r) >= it: a lower bound)", "s"),
    ("rho", "Floquet spectral radius rho", ""),
    ("efold", "e-fold time T / ln(1/rho)", "s"),
    ("not_converged", "share not converged by tf", ""),
)


def fmt(name: str, v: float) -> str:
    """A number as the table shows it ("none" where there is none, never a made-up value)."""
    if name == "efold" and v == math.inf:
        return "inf (no local decay)"
    if not math.isfinite(v):
        return "none"
    if name == "rho":
        return f"{v:.6f}"
    if name == "not_converged":
        return f"{v:.2%}"
    return f"{v:.3f}"


def stages(sec: dict, draw_s: float) -> str:
    """The status line's stage times, each measured (rsjax._explore._answer.Answer.seconds)."""
    rate = (
        f"Floquet {sec['floquet']:.2f} on its own thread"
        + (f", {sec['floquet_wait']:.2f} of it waited for" if sec["floquet_wait"] >= 0.005 else "")
        if sec["floquet"] > 0
        else "Floquet rate reused"
    )
    slowest = f"slowest trajectory {sec['slowest']:.2f}"
    first = f"provisional answer after {sec['provisional']:.2f}, " if "provisional" in sec else ""
    return f"{first}settle {sec['settle']:.2f}, {slowest}, {rate}, drawing {draw_s:.2f}"


def status(state: str, text: str, generation: int) -> str:
    """The status line: ``state`` busy, ready or error; ``text`` is HTML already."""
    return (
        f'<span class="rsjax-state" data-state="{state}" data-generation="{generation}">'
        f"<b>{state}</b>: {text}</span>"
    )


def numbers(ans: Answer) -> str:
    """The point, the table of its numbers and the settings as JSON."""
    nums = ans.numbers()
    rows = []
    for name, what, unit in NUMBERS:
        v = nums[name]
        shown = fmt(name, v) + (f" {unit}" if unit and math.isfinite(v) else "")
        if name == "worst" and v == math.inf:  # some draws had not converged by tf
            shown = f"> {nums['tf']:g} s ({nums['beyond_tf']:.2%} not converged by tf)"
        if name == "worst" and math.isfinite(v):
            shown += " (a near miss: ill-conditioned)" if nums["worst_near_miss"] else ""
        rows.append(
            f'<tr><td>{html.escape(what)}</td><td class="rsjax-value" data-name="{name}" '
            f'data-value="{v!r}">{html.escape(shown)}</td></tr>'
        )
    s = ans.settings
    n = ans.settle.samples  # the draws this answer is from: the first slice of them if provisional
    rows.append(f"<tr><td>near misses among the samples</td><td>{nums['near_misses']} of {n}</td></tr>")
    point = (
        f"k_u={s.k_u:g}, k_v={s.k_v:g}, M={s.M:g}, T={s.T:g} s, eps={s.eps:g}, r={s.radius:g}; "
        f"{s.count} initial conditions ({s.measure}, seed {s.seed}), dt={s.dt:g} s, tf={s.tf:g} s"
    )
    if ans.provisional:
        point = f"PROVISIONAL, from the first {n} of the {s.count} draws (the full answer follows): " + point
    return (
        f"<div>{html.escape(point)}</div><table>{''.join(rows)}</table>"
        f"<div class=\"rsjax-settings\" data-json='{html.escape(s.to_json(), quote=True)}'></div>"
    )


def copy_buttons(s: Settings) -> str:
    """The two buttons that copy the settings as a Python call and as a sweep TOML."""
    button = (
        '<button class="rsjax-copy-{kind}" data-text="{text}" '
        'onclick="navigator.clipboard.writeText(this.dataset.text)">Copy as {label}</button> '
    )
    call, toml = s.python_call(), s.toml()
    return button.format(kind="python", text=html.escape(call, quote=True), label="a Python call") + (
        button.format(kind="toml", text=html.escape(toml, quote=True), label="a sweep TOML")
    )
