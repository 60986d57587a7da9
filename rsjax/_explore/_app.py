"""rsjax.explore: an ipywidgets application over one point of (k_u, k_v, M, T, eps) and its sampled
initial conditions. Every slider move recomputes the answer (rsjax._explore._answer) and redraws
it; the moves are served newest first on a worker thread (rsjax._explore._worker), the widgets
and their drawing are rsjax._explore._view, the HTML of the page's parts rsjax._explore._page."""

from __future__ import annotations

import html
import threading
import time
from typing import Any

from .. import _checks
from .._options import DT, TF
from .._precision import scoped
from . import _page
from ._answer import Answer, Computer
from ._heatmap import Heatmap, compute, from_landscape
from ._settings import SLIDERS, Settings
from ._view import View
from ._worker import Worker


class Explorer:
    """The explorer's state and widgets (``widget``, shown when the Explorer is a cell's value).

    settings: the current Settings; answer: the last Answer drawn (None before the first);
    generation: how many answers have been drawn; heatmap: the landscape context (None where
    there is none); seconds: the last answer's stage times; kernels: how many engine kernels the
    warm-up after the first answer asked for. set(...) moves sliders as a user would (one move);
    click_heatmap(event) is the heatmap's click handler; wait() blocks until every move so far is
    answered; python_call() and toml() are the current settings as code."""

    def __init__(
        self,
        settings: Settings,
        landscape="compute",
        *,
        background: bool = True,
        heatmap_num: int = 6,
        heatmap_count: int = 32,
    ):
        self._computer = Computer(settings)
        self._wanted = settings
        self.answer: Answer | None = None
        self.generation = 0
        self.error: str | None = None
        self.heatmap: Heatmap | None = None
        self.seconds: dict = {}
        # provisional answers drawn (a move's first slice of draws, before its full answer) and
        # the seconds the last one took from its move
        self.provisionals = 0
        self.provisional_seconds: float | None = None
        self.kernels = 0
        self._last = ""
        self._heat_todo = None
        # the kernels other settings need, built once after the first answer (set once built)
        self._warmed = threading.Event()
        self._warming: threading.Thread | None = None
        if landscape == "compute":
            self._heat_todo = lambda s: compute(s, heatmap_num, heatmap_count)
        elif landscape is not None and landscape is not False:
            self.heatmap = from_landscape(landscape, settings)
        self.view = View(settings, self._request, lambda k_u, k_v: self.set(k_u=k_u, k_v=k_v))
        self.view.show_code(settings)
        self._state("busy", "starting: the first answer compiles the engine's kernels")
        self._worker = Worker(self._serve, self._once, background)
        self._request()

    # the widgets, as the page and the tests reach them
    widget = property(lambda self: self.view.widget)
    sliders = property(lambda self: self.view.sliders)
    status = property(lambda self: self.view.status)
    numbers = property(lambda self: self.view.numbers)
    panels = property(lambda self: self.view.panels)
    heat_image = property(lambda self: self.view.heat_image)
    code = property(lambda self: self.view.code)
    copy = property(lambda self: self.view.copy)
    _heat_view = property(lambda self: self.view.heat_view)

    @property
    def background(self) -> bool:
        return self._worker.background

    def _repr_mimebundle_(self, **kwargs):
        """The widget, with a one-line text form where widgets do not run (a static page)."""
        bundle = self.widget._repr_mimebundle_(**kwargs)
        bundle["text/plain"] = repr(self)
        return bundle

    def _state(self, state: str, text: str) -> None:
        self.view.show_state(state, text, self.generation)

    # ---- moves

    def set(self, **values) -> None:
        """Move the named sliders to these values at once, as one move (k_u=..., k_v=..., M, T,
        eps, radius, count). A value outside a slider's range is refused, naming it."""
        self.view.check(values)
        self.view.move(values)
        self._request()

    def click_heatmap(self, event: dict) -> None:
        """The heatmap's click handler (ipyevents' event dict: ``dataX``, ``dataY``, the pixel in
        the image): moves (k_u, k_v) to the point clicked, within the sliders' ranges."""
        self.view.click(event)

    def _request(self) -> None:
        try:
            s = self._wanted.replace(**self.view.values())
        except ValueError as e:
            self._state("error", html.escape(str(e)))
            return
        self._wanted = s
        self.view.show_code(s)
        if self.answer is not None:
            self._state("busy", "computing")
        self._worker.request(s)

    def _serve(self, n: int, s: Settings, superseded) -> None:
        t0 = time.perf_counter()

        def provisional(ans: Answer) -> None:
            # the first slice's answer, drawn at once and marked so; the full one follows
            draw_s = self.view.draw(ans, self.heatmap)
            self.provisionals += 1
            took = time.perf_counter() - t0
            self.provisional_seconds = took
            self._state(
                "busy",
                f"provisional: {ans.settle.samples} of {s.count} draws, answered in {took:.2f} s "
                f"(drawing {draw_s:.2f}); refining with all {s.count}",
            )

        try:
            ans = self._computer(s, superseded=superseded, provisional=provisional)
            if ans is None or superseded():
                return  # a newer move came in: it is served next, this one is dropped
            self._draw(ans, time.perf_counter() - t0)
            self.error = None
        except Exception as e:  # shown, never swallowed: the status line and .error say it
            self.error = f"{type(e).__name__}: {e}"
            self._state("error", html.escape(self.error))
            return
        self._state("busy" if superseded() else "ready", self._last)

    def _draw(self, ans: Answer, compute_s: float) -> None:
        draw_s = self.view.draw(ans, self.heatmap)
        self.answer = ans
        self.generation += 1
        self._last = f"answered in {compute_s + draw_s:.2f} s ({_page.stages(ans.seconds, draw_s)})"
        self.seconds = dict(ans.seconds, drawing=draw_s, total=compute_s + draw_s)

    # ---- once, after the first answer

    def _once(self) -> None:
        if self.answer is None:
            return
        if self._warming is None:
            # on a thread of its own, so that moves are answered meanwhile (a move that needs a
            # kernel still compiling waits for that one only)
            self._warming = threading.Thread(target=self._warm, name="rsjax-explore-warm", daemon=True)
            self._warming.start()
            if not self.background:
                self._warming.join()
        if self._heat_todo is not None:
            todo, self._heat_todo = self._heat_todo, None
            self._state("busy", "computing the landscape heatmap (once)")
            note = ""
            try:
                self.heatmap = todo(self.answer.settings)
                self.view.draw_heatmap(self.heatmap, self.answer.settings)
            except Exception as e:  # the answers go on without it; the status line says why
                self.error = f"heatmap: {type(e).__name__}: {e}"
                note = f"; no heatmap: {html.escape(self.error)}"
            if not self._worker.pending():
                self._state("ready", self._last + note)

    def _warm(self) -> None:
        try:
            self.kernels = self._computer.warm()
        except Exception as e:  # the moves go on and build what they need; the status line says why
            self.error = f"building kernels: {type(e).__name__}: {e}"
            self._state("ready", self._last + f"; {html.escape(self.error)}")
        finally:
            self._warmed.set()

    def wait(self, timeout: float | None = 120.0) -> Explorer:
        """Block until every move so far is answered and drawn, and the kernels other settings need
        are built (raises TimeoutError after ``timeout`` seconds)."""
        t0 = time.monotonic()
        if not self._worker.wait(timeout):
            raise TimeoutError(f"explore: no answer within {timeout} s")
        left = None if timeout is None else max(0.0, timeout - (time.monotonic() - t0))
        if self.answer is not None and not self._warmed.wait(left):
            raise TimeoutError(f"explore: the kernels were not built within {timeout} s")
        return self

    def close(self) -> None:
        """Stop the worker thread and close the widgets."""
        self._worker.close()
        self._computer.close()
        self.view.close()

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
            f"r={s.radius:g}, {s.count} ICs; "
            + (f"{self.generation} answers drawn" if self.generation else "computing its first answer")
            + "; its widgets run in Jupyter and Voilà>"
        )


@scoped  # float64 inside, whatever the caller's JAX (rsjax._precision)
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
    tf: float = TF,
    dt: float = DT,
    landscape: Any = "compute",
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
    the same point as a sweep TOML). The first answer compiles the engine's kernels; then, on a
    thread of its own, the explorer builds every other kernel its sliders' ranges can need, so no
    move compiles (``wait()`` also waits for those).

    landscape: "compute" (default: a heatmap_num x heatmap_num log grid over the sliders' gain
    ranges, heatmap_count initial conditions each, computed once after the first answer), an
    rsjax.Landscape, a landscape Dataset or the path of a sweep output (.nc, .zarr) to read it
    from, or None for no heatmap. background: compute on a worker thread (default; False answers
    each move before returning, and explore() returns once the first answer is drawn and the
    kernels are built: for scripts and tests)."""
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
