"""The explorer's figures (rsjax.explore), on Figures they are given (Agg, no pyplot: the explorer
turns them into PNGs). The axes and their artists are made once and only their data change on each
answer: laying out and labelling four axes anew costs more than the rest of a move.

Panels: the survival curve of the sampled hitting times (Kaplan-Meier, its pointwise band, the
quantiles' intervals and the largest found, a lower bound of T(eps, r)), as Settle.plot draws it;
then, for the slowest trajectory, log |x^(t)| against eps, the controls as applied (zero from the
hitting time on: the switch latches) and the contact point's path (Fig. 3), as Solution.plot does.
HeatmapView: the worst case over (k_u, k_v), the grid's best point and the current one."""

from __future__ import annotations

import numpy as np

from ._grid import cell_edges


def _log_axis(axis) -> None:
    """A log axis labelled in plain numbers (0.1, 1, 10): the default labels are mathtext
    (10^{-1}), whose parsing and layout cost more than everything else in a redraw."""
    from matplotlib.ticker import FuncFormatter, NullFormatter

    axis.set_major_formatter(FuncFormatter(lambda v, _pos: f"{v:g}"))
    axis.set_minor_formatter(NullFormatter())


def _edges(v) -> np.ndarray:
    """Cell edges around the heatmap's log-spaced centres (geometric midpoints, the ends mirrored)."""
    return cell_edges(v, log=True)


def _quantile_mark(ax, q: float, v: dict) -> list:
    """A quantile's estimate (a tick) and its confidence interval (a grey bar) at height 1 - q.
    Where the sample bounds it only from below (ci_high None: too few draws beyond it), the bar
    stops at the estimate and a short dotted arrow says "no upper bound" (a bar drawn on to tf
    would read as the survival curve levelling off at 1 - q)."""
    lo = v["ci_low"] if v["ci_low"] is not None else v["value"]
    y = 1 - q
    if v["ci_high"] is not None:
        out = ax.plot([lo, v["ci_high"]], [y, y], "-", color="gray", lw=3, alpha=0.7)
        name = f"q{q:g}"
    else:
        out = ax.plot([lo, v["value"]], [y, y], "-", color="gray", lw=3, alpha=0.7)
        # a short arrow to the right of the estimate (28 points), its head away from it
        out += [
            ax.annotate(
                "",
                xy=(v["value"], y),
                xycoords="data",
                xytext=(28, 0),
                textcoords="offset points",
                arrowprops={"arrowstyle": "<-", "ls": ":", "color": "gray", "lw": 0.8},
            )
        ]
        name = f"q{q:g} (no upper bound)"
    out += ax.plot(v["value"], y, "|", color="k", ms=10)
    out.append(ax.text(v["value"], y * 1.15, name, fontsize=7, ha="center"))
    return out


class Panels:
    """The four panels of an explorer answer (rsjax._explore._answer.Answer) on ``fig``."""

    def __init__(self, fig):
        self.fig = fig
        fig.subplots_adjust(left=0.07, right=0.98, bottom=0.08, top=0.95, wspace=0.22, hspace=0.38)
        (self.surv, self.norm), (self.ctrl, self.path) = fig.subplots(2, 2)
        ax = self.surv
        (self.s_line,) = ax.plot([], [], drawstyle="steps-post", label="P(tau > t), Kaplan-Meier")
        self.s_band = None
        self.s_marks: list = []
        self.s_max = ax.axvline(np.nan, color="k", lw=1, label="largest found (lower bound of T)")
        ax.set_xlabel("t [s]")
        ax.set_ylabel("P(tau > t) [1]")
        ax.set_yscale("log")
        _log_axis(ax.yaxis)
        ax = self.norm
        (self.n_line,) = ax.plot([], [], label="|x^(t)|")
        self.n_eps = ax.axhline(np.nan, color="r", lw=1, ls="--", label="eps")
        ax.set_yscale("log")
        _log_axis(ax.yaxis)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("|x^(t)| [1]")
        ax = self.ctrl
        (self.u_line,) = ax.plot([], [], label="u (16), applied")
        (self.v_line,) = ax.plot([], [], label="v (17), applied")
        ax.set_xlabel("t [s]")
        ax.set_ylabel("velocity [rad s-1]")
        self.hits = [
            a.axvline(np.nan, color="k", lw=0.8, ls=":", label="hitting time") for a in (self.norm, self.ctrl)
        ]
        ax = self.path
        (self.p_line,) = ax.plot([], [], label="contact point", zorder=1)
        (self.p_start,) = ax.plot([], [], "o", ms=8, mfc="w", mec="g", mew=2, label="start", zorder=3)
        (self.p_end,) = ax.plot([], [], "X", ms=9, mfc="r", mec="k", label="end", zorder=3)
        ax.set_xlabel("x [1] (sphere radii)")
        ax.set_ylabel("y [1] (sphere radii)")
        ax.set_aspect("equal", adjustable="datalim")
        self.empty = [
            a.text(0.5, 0.5, "", ha="center", va="center", transform=a.transAxes)
            for a in (self.norm, self.ctrl, self.path)
        ]
        # five ticks an axis and one legend: each label is laid out anew on every redraw, and
        # legends and ticks were half of a redraw's time; the other panels say in their titles
        # what each line is
        from matplotlib.ticker import MaxNLocator

        for a in (self.surv, self.norm, self.ctrl, self.path):
            a.grid(True, alpha=0.3)
            a.xaxis.set_major_locator(MaxNLocator(5))
        for a in (self.ctrl, self.path):
            a.yaxis.set_major_locator(MaxNLocator(5))
        self.s_legend = self.surv.legend(fontsize=7, loc="upper right")

    def update(self, answer) -> None:
        self._survival(answer.settle)
        if getattr(answer, "provisional", False):  # the first slice of the draws only
            title = self.surv.get_title()
            self.surv.set_title(
                f"PROVISIONAL ({answer.settle.samples} of {answer.settings.count} draws). {title}",
                fontsize=9,
            )
        sol = answer.slowest
        for t in self.empty:
            t.set_text("" if sol is not None else "no sampled trajectory to show")
        if sol is not None:
            self._trajectory(sol, answer.settings.eps, answer.slowest_converged)
        else:
            for line in (self.n_line, self.u_line, self.v_line, self.p_line, self.p_start, self.p_end):
                line.set_data([], [])

    def _survival(self, res) -> None:
        ax, c = self.surv, res.survival_curve
        floor = 0.5 / max(res.samples, 1)  # a log axis has no 0: the band's zeros are drawn here
        self.s_line.set_data(c["t"], np.maximum(c["S"], floor))
        if self.s_band is not None:
            self.s_band.remove()
        self.s_band = ax.fill_between(
            c["t"],
            np.maximum(c["lo"], floor),
            np.maximum(c["hi"], floor),
            step="post",
            alpha=0.25,
            color="C0",
        )
        for a in self.s_marks:
            a.remove()
        self.s_marks = []
        for q, v in res.quantiles.items():
            if float(q) < 1 and v["value"] is not None:
                self.s_marks += _quantile_mark(ax, float(q), v)
        T = res.T_estimate
        ax.set_xlim(0.0, res.tf)
        ax.set_ylim(floor * 0.8, 1.5)
        if res.beyond_tf > 0:  # no finite worst case: the line marks tf, which T(eps, r) exceeds
            self.s_max.set_xdata([res.tf] * 2)
            self.s_legend.get_texts()[1].set_text("tf: T(eps, r) exceeds it")
            bound = f"T(eps, r) > tf = {res.tf:g} s: {res.beyond_tf:.2%} not converged by tf"
        else:
            self.s_max.set_xdata([np.nan if T is None else T] * 2)
            self.s_legend.get_texts()[1].set_text("largest found (lower bound of T)")
            bound = "none converged" if T is None else f"largest found {T:.1f} s, a lower bound of T(eps, r)"
        ax.set_title(f"Survival of the hitting time, {res.confidence:.0%} band; {bound}", fontsize=9)

    def _trajectory(self, sol, eps: float, converged: bool = True) -> None:
        t, st = sol.times, sol.states
        hit = float(sol.hitting_time)
        keep = np.isfinite(st[:, 0])
        t, st = t[keep], st[keep]
        n = np.linalg.norm(st, axis=-1)
        u, v = (a[keep] for a in sol.controls())
        t_end = hit if np.isfinite(hit) else float(t[-1])
        if not t_end > 0:  # started inside the ball (r < eps): show what was stored
            t_end = float(t[-1]) if t[-1] > 0 else 1.0
        self.n_line.set_data(t, n)
        self.n_eps.set_ydata([eps, eps])
        self.norm.set_xlim(0.0, t_end * 1.03)
        self.norm.set_ylim(min(eps, float(n.min())) / 2, float(n.max()) * 2)
        self.u_line.set_data(t, u)
        self.v_line.set_data(t, v)
        self.ctrl.set_xlim(0.0, t_end * 1.03)
        top = float(max(np.abs(u).max(), np.abs(v).max(), 1e-12))
        self.ctrl.set_ylim(-1.08 * top, 1.08 * top)
        for line in self.hits:
            line.set_xdata([hit, hit])
        if converged:
            what = f"|x^(t)| of the slowest trajectory, eps dashed red; hit at {hit:.3f} s (dotted)"
        else:
            what = (
                f"|x^(t)| of a trajectory NOT converged by tf = {float(sol.tf):g} s (the farthest at tf), "
                "eps dashed red"
            )
        self.norm.set_title(what, fontsize=9)
        self.ctrl.set_title(
            "Its velocities (Fig. 2): u (16) blue, v (17) orange, zero once |x^| < eps", fontsize=9
        )
        self.p_line.set_data(st[:, 0], st[:, 1])
        self.p_start.set_data(st[:1, 0], st[:1, 1])
        self.p_end.set_data(st[-1:, 0], st[-1:, 1])
        self.path.relim()
        self.path.autoscale_view()
        self.path.set_title("Its contact point's path (Fig. 3): start o, end x", fontsize=9)


class HeatmapView:
    """The worst-case hitting time over (k_u, k_v) of a heatmap (rsjax._explore._heatmap.Heatmap),
    its best point and the current (k_u, k_v), on ``fig``. ``ax`` maps a click (its transData)."""

    def __init__(self, fig, heat):
        import matplotlib

        self.fig, self.heat = fig, heat
        fig.subplots_adjust(left=0.15, right=0.97, bottom=0.12, top=0.8)
        self.ax = ax = fig.subplots()
        # grey: some initial condition had not converged by tf (the worst case is then beyond tf)
        cmap = matplotlib.colormaps["viridis"].with_extremes(bad="0.75")
        z = np.ma.masked_invalid(np.where(np.isfinite(heat.worst), heat.worst, np.nan))
        mesh = ax.pcolormesh(_edges(heat.k_u), _edges(heat.k_v), z.T, cmap=cmap, shading="flat")
        ax.set_xscale("log")
        ax.set_yscale("log")
        _log_axis(ax.xaxis)
        _log_axis(ax.yaxis)
        fig.colorbar(mesh, ax=ax, label="worst hitting time [s]", pad=0.02)
        if heat.best is not None:
            ax.plot(*heat.best, "o", ms=8, mfc="none", mec="w", mew=2)
        (self.mark,) = ax.plot([], [], "*", ms=16, mfc="r", mec="k")
        ax.set_xlim(_edges(heat.k_u)[[0, -1]])
        ax.set_ylim(_edges(heat.k_v)[[0, -1]])
        ax.set_xlabel("k_u [s-1]")
        ax.set_ylabel("k_v [s-1]")
        self.title = ax.set_title("", fontsize=8)

    def update(self, current: tuple, moved: bool) -> None:
        """Mark ``current`` (k_u, k_v); ``moved``: the current M, T, eps or radius differ from the
        heatmap's, which the title then says."""
        self.mark.set_data([current[0]], [current[1]])
        note = "\nthe current M, T, eps or r differ from it" if moved else ""
        self.title.set_text(
            f"{self.heat.title}{note}\nstar: current, circle: best of the grid; grey: not all "
            "converged by tf\nclick to move there"
        )
