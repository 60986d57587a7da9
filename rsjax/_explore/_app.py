"""rsjax.explore: an ipywidgets application over one point of (k_u, k_v, M, T, eps) and its sampled
initial conditions. Every slider move recomputes the answer (rsjax._explore._answer) on a worker
thread and redraws it; a move that comes in while one is computing supersedes it (the running one
stops at its next stage and is dropped), so work never queues behind the user.

The page's parts carry CSS classes (``rsjax-explorer``, ``rsjax-k_u`` ... ``rsjax-count``,
``rsjax-status``, ``rsjax-numbers``) and the numbers carry data attributes, so a browser test can
find them (tests/browser)."""

from __future__ import annotations

import html
import io
import math
import threading
import time

from .. import _checks
from ._answer import Answer, Computer
from ._heatmap import Heatmap, compute, from_landscape
from ._settings import COUNTS, SLIDERS, Settings, label

# the figures' size in pixels is inches x DPI; a click on the heatmap maps back through it
DPI = 80
PANELS_INCHES = (11.0, 7.5)
HEATMAP_INCHES = (5.2, 4.4)
CONTROLS_WIDTH = "560px"
NUMBERS = (
    ("median", "median hitting time", "s"),
    ("q90", "q0.9 hitting time", "s"),
    ("worst", "worst found (a lower bound of T(eps, r))", "s"),
    ("rho", "Floquet spectral radius rho", ""),
    ("efold", "e-fold time T / ln(1/rho)", "s"),
    ("not_converged", "share not converged by tf", ""),
)


def _widgets():
    try:
        import ipywidgets
    except ImportError:  # pragma: no cover - the message is the point
        raise ImportError("rsjax.explore needs ipywidgets: pip install 'rsjax[explore]'") from None
    return ipywidgets


def _offered(slider) -> tuple:
    """The values a SelectionSlider offers (its options are (label, value) pairs)."""
    return tuple(o[1] for o in slider.options)


def _fmt(name: str, v: float) -> str:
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
    return f"settle {sec['settle']:.2f}, {slowest}, {rate}, drawing {draw_s:.2f}"


class Explorer:
    """The explorer's state and widgets (``widget``, shown when the Explorer is a cell's value).

    settings: the current Settings; answer: the last Answer drawn (None before the first);
    generation: how many answers have been drawn; heatmap: the landscape context (None where
    there is none). set(...) moves sliders as a user would (one move); click_heatmap(event) is the
    heatmap's click handler; wait() blocks until every move so far is answered; python_call() and
    toml() are the current settings as code."""

    def __init__(
        self,
        settings: Settings,
        landscape="compute",
        *,
        background: bool = True,
        heatmap_num: int = 6,
        heatmap_count: int = 32,
    ):
        w = _widgets()
        self.background = bool(background)
        self._computer = Computer(settings)
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._idle = threading.Event()
        self._idle.set()
        self._requested = 0
        self._served = 0
        self._wanted = settings
        self._muted = False
        self._closed = False
        self.answer: Answer | None = None
        self.generation = 0
        self.error: str | None = None
        self.heatmap: Heatmap | None = None
        self.seconds: dict = {}
        self.kernels = 0  # how many engine kernels the warm-up asked for (built or found built)
        self._last = ""
        self._heat_todo = None
        # the kernels other settings need, built once after the first answer (set once built)
        self._warmed = threading.Event()
        self._warming: threading.Thread | None = None
        if landscape == "compute":
            self._heat_todo = lambda s: compute(s, heatmap_num, heatmap_count)
        elif landscape is not None and landscape is not False:
            self.heatmap = from_landscape(landscape, settings)
        self._build(w, settings)
        if self.background:
            self._thread = threading.Thread(target=self._loop, name="rsjax-explore", daemon=True)
            self._thread.start()
        self._request()

    # ---- widgets

    def _build(self, w, s: Settings) -> None:
        from matplotlib.figure import Figure

        self.sliders = {}
        for name, sl in SLIDERS.items():
            self.sliders[name] = self._slider(w, sl.label, sl.values([getattr(s, name)]), getattr(s, name))
        self.sliders["count"] = self._slider(w, "count", tuple(sorted(set(COUNTS) | {s.count})), s.count)
        for name, sl in self.sliders.items():
            sl.add_class(f"rsjax-{name}")
            sl.observe(self._moved, names="value")
        self.status = w.HTML().add_class("rsjax-status")
        self.numbers = w.HTML().add_class("rsjax-numbers")
        self.panels = w.Image(format="png", layout=w.Layout(width=f"{PANELS_INCHES[0] * DPI:.0f}px"))
        self.heat_image = w.Image(format="png", layout=w.Layout(width=f"{HEATMAP_INCHES[0] * DPI:.0f}px"))
        self.heat_image.add_class("rsjax-heatmap")
        self.heat_image.layout.display = "none"  # until there is a heatmap to show
        self.code = w.Textarea(layout=w.Layout(width="100%", height="230px"))
        self.copy = w.HTML().add_class("rsjax-copy")
        from .._plot._explore import Panels

        self._panels = Panels(Figure(figsize=PANELS_INCHES, dpi=DPI))
        self._heat_view = None
        try:
            from ipyevents import Event
        except ImportError:  # the heatmap still shows; it only does not take clicks
            self._events = None
        else:
            self._events = Event(source=self.heat_image, watched_events=["click"])
            self._events.on_dom_event(self.click_heatmap)
        # a fixed width: the numbers' and the status line's text change length on every move, and a
        # column that followed them moved the heatmap beside it (a click landed elsewhere)
        controls = w.VBox(
            [*self.sliders.values(), self.status, self.numbers],
            layout=w.Layout(width=CONTROLS_WIDTH, min_width=CONTROLS_WIDTH),
        ).add_class("rsjax-controls")
        code = w.Accordion(children=[w.VBox([self.copy, self.code])], titles=("Settings as code",))
        self.widget = w.VBox([w.HBox([controls, self.heat_image]), self.panels, code]).add_class(
            "rsjax-explorer"
        )
        self._show_code(s)
        self._show_state("busy", "starting: the first answer compiles the engine's kernels")

    @staticmethod
    def _slider(w, description: str, values: tuple, value):
        # a SelectionSlider: the browser sends back the index of an option, so the value is exact
        return w.SelectionSlider(
            options=[(label(v), v) for v in values],
            value=value,
            description=description,
            continuous_update=False,  # a move is answered on release, not on every pixel of a drag
            style={"description_width": "70px"},
            layout=w.Layout(width="360px"),
        )

    def _repr_mimebundle_(self, **kwargs):
        """The widget, with a one-line text form where widgets do not run (a static page)."""
        bundle = self.widget._repr_mimebundle_(**kwargs)
        bundle["text/plain"] = repr(self)
        return bundle

    def _read(self) -> Settings:
        v = {k: sl.value for k, sl in self.sliders.items()}
        return self._wanted.replace(**{k: (int(x) if k == "count" else float(x)) for k, x in v.items()})

    # ---- moves

    def _moved(self, change) -> None:
        if not self._muted:
            self._request()

    def set(self, **values) -> None:
        """Move the named sliders to these values at once, as one move (k_u=..., k_v=..., M, T,
        eps, radius, count). A value outside a slider's range is refused, naming it."""
        unknown = set(values) - set(self.sliders)
        if unknown:
            raise ValueError(
                f"{sorted(unknown)[0]}: not a slider of the explorer ({', '.join(self.sliders)})"
            )
        for k, v in values.items():
            if k == "count":
                counts = _offered(self.sliders[k])
                if v not in counts:
                    raise ValueError(f"count: must be one of {', '.join(map(str, counts))}, got {v!r}")
            else:
                lo, hi = SLIDERS[k].lo, SLIDERS[k].hi
                if not (isinstance(v, (int, float)) and lo <= v <= hi):
                    raise ValueError(f"{k}: must be a number in [{lo:g}, {hi:g}], got {v!r}")
        self._muted = True
        try:
            for k, v in values.items():
                sl = self.sliders[k]
                if k != "count" and v not in _offered(sl):
                    # a value off the grid joins the slider's options, so it is used exactly
                    sl.options = [(label(x), x) for x in SLIDERS[k].values(_offered(sl) + (float(v),))]
                sl.value = float(v) if k != "count" else v
        finally:
            self._muted = False
        self._request()

    def click_heatmap(self, event: dict) -> None:
        """The heatmap's click handler (ipyevents' event dict: ``dataX``, ``dataY``, the pixel in
        the image): moves (k_u, k_v) to the point clicked, within the sliders' ranges."""
        if self._heat_view is None or "dataX" not in event:
            return
        ax = self._heat_view.ax
        height = HEATMAP_INCHES[1] * DPI
        x, y = ax.transData.inverted().transform((float(event["dataX"]), height - float(event["dataY"])))
        (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
        if not (x0 <= x <= x1 and y0 <= y <= y1):
            return  # outside the plot: the colour bar, the labels
        # to the sliders' grid: a click is only as precise as the heatmap's pixels
        self.set(k_u=SLIDERS["k_u"].nearest(x), k_v=SLIDERS["k_v"].nearest(y))

    def _request(self) -> None:
        try:
            s = self._read()
        except ValueError as e:
            self._show_state("error", html.escape(str(e)))
            return
        with self._lock:
            self._wanted = s
            self._requested += 1
            self._idle.clear()
        self._show_code(s)
        if self.answer is not None:
            self._show_state("busy", "computing")
        if self.background:
            self._wake.set()
        else:
            self._serve()

    def _loop(self) -> None:
        while not self._closed:
            self._wake.wait()
            self._wake.clear()
            if not self._closed:
                self._serve()

    def _serve(self) -> None:
        while True:
            with self._lock:
                n, s = self._requested, self._wanted
                if self._served == n:
                    break
            t0 = time.perf_counter()
            try:
                ans = self._computer(s, superseded=lambda n=n: self._requested != n)
                if ans is None or self._requested != n:
                    continue  # a newer move came in: it is served next, this one is dropped
                self._draw(ans, time.perf_counter() - t0)
                self.error = None
            except Exception as e:  # shown, never swallowed: the status line and .error say it
                self.error = f"{type(e).__name__}: {e}"
                self._show_state("error", html.escape(self.error))
            with self._lock:
                self._served = n
            if self.error is None:
                self._show_state("ready" if self._requested == n else "busy", self._last)
        if self._warming is None and self.answer is not None:
            # on a thread of its own, so that moves are answered meanwhile (a move that needs a
            # kernel still compiling waits for that one only)
            self._warming = threading.Thread(target=self._warm, name="rsjax-explore-warm", daemon=True)
            self._warming.start()
            if not self.background:
                self._warming.join()
        if self._heat_todo is not None and self.answer is not None:
            todo, self._heat_todo = self._heat_todo, None
            self._show_state("busy", "computing the landscape heatmap (once)")
            note = ""
            try:
                self.heatmap = todo(self.answer.settings)
                self._draw_heatmap(self.answer.settings)
            except Exception as e:  # the answers go on without it; the status line says why
                self.error = f"heatmap: {type(e).__name__}: {e}"
                note = f"; no heatmap: {html.escape(self.error)}"
            if self._requested != self._served:
                return self._serve()
            self._show_state("ready", self._last + note)
        with self._lock:
            if self._requested == self._served:
                self._idle.set()

    def _warm(self) -> None:
        try:
            self.kernels = self._computer.warm()
        except Exception as e:  # the moves go on and build what they need; the status line says why
            self.error = f"building kernels: {type(e).__name__}: {e}"
            self._show_state("ready", self._last + f"; {html.escape(self.error)}")
        finally:
            self._warmed.set()

    def wait(self, timeout: float | None = 120.0) -> Explorer:
        """Block until every move so far is answered and drawn, and the kernels other settings need
        are built (raises TimeoutError after ``timeout`` seconds)."""
        t0 = time.monotonic()
        if not self._idle.wait(timeout):
            raise TimeoutError(f"explore: no answer within {timeout} s")
        left = None if timeout is None else max(0.0, timeout - (time.monotonic() - t0))
        if self.answer is not None and not self._warmed.wait(left):
            raise TimeoutError(f"explore: the kernels were not built within {timeout} s")
        return self

    def close(self) -> None:
        """Stop the worker thread and close the widgets."""
        self._closed = True
        self._wake.set()
        self._computer.close()
        self.widget.close()

    # ---- drawing

    def _png(self, fig) -> bytes:
        buf = io.BytesIO()
        # the fastest zlib level: a larger PNG costs less than compressing it harder on every move
        fig.savefig(buf, format="png", dpi=DPI, pil_kwargs={"compress_level": 1})
        return buf.getvalue()

    def _draw(self, ans: Answer, compute_s: float) -> None:
        t0 = time.perf_counter()
        self._panels.update(ans)
        self.panels.value = self._png(self._panels.fig)
        self._show_numbers(ans)
        if self.heatmap is not None:
            self._draw_heatmap(ans.settings)
        draw_s = time.perf_counter() - t0
        self.answer = ans
        self.generation += 1
        sec = ans.seconds
        self._last = f"answered in {compute_s + draw_s:.2f} s ({stages(sec, draw_s)})"
        self.seconds = dict(sec, drawing=draw_s, total=compute_s + draw_s)

    def _draw_heatmap(self, s: Settings) -> None:
        from matplotlib.figure import Figure

        from .._plot._explore import HeatmapView

        if self._heat_view is None or self._heat_view.heat is not self.heatmap:
            self._heat_view = HeatmapView(Figure(figsize=HEATMAP_INCHES, dpi=DPI), self.heatmap)
        self._heat_view.update((s.k_u, s.k_v), self.heatmap.differs(s))
        self.heat_image.value = self._png(self._heat_view.fig)
        self.heat_image.layout.display = None

    def _show_state(self, state: str, text: str) -> None:
        self.status.value = (
            f'<span class="rsjax-state" data-state="{state}" data-generation="{self.generation}">'
            f"<b>{state}</b>: {text}</span>"
        )

    def _show_numbers(self, ans: Answer) -> None:
        nums = ans.numbers()
        rows = []
        for name, what, unit in NUMBERS:
            v = nums[name]
            shown = _fmt(name, v) + (f" {unit}" if unit and math.isfinite(v) else "")
            if name == "worst" and math.isfinite(v):
                shown += " (a near miss: ill-conditioned)" if nums["worst_near_miss"] else ""
            rows.append(
                f'<tr><td>{html.escape(what)}</td><td class="rsjax-value" data-name="{name}" '
                f'data-value="{v!r}">{html.escape(shown)}</td></tr>'
            )
        s = ans.settings
        rows.append(
            f"<tr><td>near misses among the samples</td><td>{nums['near_misses']} of {s.count}</td></tr>"
        )
        point = (
            f"k_u={s.k_u:g}, k_v={s.k_v:g}, M={s.M:g}, T={s.T:g} s, eps={s.eps:g}, r={s.radius:g}; "
            f"{s.count} initial conditions ({s.measure}, seed {s.seed}), dt={s.dt:g} s, tf={s.tf:g} s"
        )
        self.numbers.value = (
            f"<div>{html.escape(point)}</div><table>{''.join(rows)}</table>"
            f"<div class=\"rsjax-settings\" data-json='{html.escape(s.to_json(), quote=True)}'></div>"
        )

    def _show_code(self, s: Settings) -> None:
        call, toml = s.python_call(), s.toml()
        self.code.value = f"# Python\n{call}\n# sweep TOML\n{toml}"
        button = (
            '<button class="rsjax-copy-{kind}" data-text="{text}" '
            'onclick="navigator.clipboard.writeText(this.dataset.text)">Copy as {label}</button> '
        )
        self.copy.value = button.format(
            kind="python", text=html.escape(call, quote=True), label="a Python call"
        ) + (button.format(kind="toml", text=html.escape(toml, quote=True), label="a sweep TOML"))

    # ---- the settings as code

    @property
    def settings(self) -> Settings:
        return self._wanted

    def python_call(self) -> str:
        return self._wanted.python_call()

    def toml(self) -> str:
        return self._wanted.toml()

    def __repr__(self) -> str:
        s = self._wanted
        return (
            f"<rsjax.Explorer at k_u={s.k_u:g}, k_v={s.k_v:g}, M={s.M:g}, T={s.T:g}, eps={s.eps:g}, "
            f"r={s.radius:g}, {s.count} ICs; {self.generation} answers drawn (interactive in Jupyter)>"
        )


def explore(
    k_u: float | None = None,
    k_v: float | None = None,
    M: float | None = None,
    T: float | None = None,
    eps: float | None = None,
    radius: float = 1.0,
    count: int = 256,
    *,
    seed: int = 0,
    measure: str = "sphere",
    tf: float = 600.0,
    dt: float = 0.01,
    landscape="compute",
    background: bool = True,
    heatmap_num: int = 6,
    heatmap_count: int = 32,
) -> Explorer:
    """An interactive study of the regulator in Jupyter (JupyterLab, Notebook 7, Voilà): sliders
    for k_u and k_v (logarithmic), M, T, eps, the initial conditions' radius and count; on every
    move the survival curve of the hitting times (its band and the largest found, a lower bound of
    T(eps, r)), |x^(t)| against eps, the controls and the path (Fig. 3) of the slowest trajectory,
    and the numbers (median, q0.9, the worst with its near-miss flag, the Floquet rho and e-fold
    time, the share not converged by tf), beside a (k_u, k_v) heatmap of the worst case: clicking
    it moves the gains there. Needs ``pip install 'rsjax[explore]'``.

    The first values default to the paper's (18). Each answer is what ``rsjax.settle(eps, radius,
    count=count, seed=seed, measure=measure, params=rsjax.params(k_u, k_v, M, T), tf=tf, dt=dt,
    verify=False)`` and ``rsjax.floquet`` give (the "Settings as code" part writes those calls, and
    the same point as a sweep TOML). Moves never recompile; the first answer compiles the engine.

    landscape: "compute" (default: a heatmap_num x heatmap_num log grid over the sliders' gain
    ranges, heatmap_count initial conditions each, computed once after the first answer), an
    rsjax.Landscape, a landscape Dataset or the path of a sweep output (.nc, .zarr) to read it
    from, or None for no heatmap. background: compute on a worker thread (default; False answers
    each move before returning, for scripts and tests)."""
    from .._params import PAPER_VALUES

    given = dict(k_u=k_u, k_v=k_v, M=M, T=T, eps=eps)
    vals = {k: (PAPER_VALUES[k] if v is None else v) for k, v in given.items()}
    for k, v in dict(vals, radius=radius).items():
        lo, hi = SLIDERS[k].lo, SLIDERS[k].hi
        if isinstance(v, (int, float)) and not isinstance(v, bool) and not lo <= v <= hi:
            raise ValueError(f"{k}: must be in the slider's range [{lo:g}, {hi:g}], got {v!r}")
    s = Settings(**vals, radius=radius, count=count, seed=seed, measure=measure, tf=tf, dt=dt).checked()
    _checks.boolean("background", background)
    _checks.integer("heatmap_num", heatmap_num, minimum=2)
    _checks.integer("heatmap_count", heatmap_count)
    return Explorer(
        s,
        landscape,
        background=background,
        heatmap_num=heatmap_num,
        heatmap_count=heatmap_count,
    )


__all__ = ["Explorer", "explore"]
