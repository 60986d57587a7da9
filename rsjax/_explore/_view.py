"""The explorer's widgets and what they draw: the sliders, the status line, the numbers, the four
panels and the heatmap (PNG images of the figures in rsjax._plot._explore), and the settings as
code. The page's parts carry CSS classes (``rsjax-explorer``, ``rsjax-controls``, ``rsjax-k_u`` ...
``rsjax-count``, ``rsjax-status``, ``rsjax-numbers``, ``rsjax-heatmap``), so a browser test can find
them (tests/browser)."""

from __future__ import annotations

import io
import time
from collections.abc import Callable

from . import _page
from ._answer import Answer
from ._heatmap import Heatmap
from ._settings import COUNTS, SLIDERS, Settings, label

# the figures' size in pixels is inches x DPI; a click on the heatmap maps back through it
DPI = 80
PANELS_INCHES = (11.0, 7.5)
HEATMAP_INCHES = (5.2, 4.4)
# a fixed width: the numbers' and the status line's text change length on every move, and a column
# that followed them moved the heatmap beside it (the same click landed elsewhere)
CONTROLS_WIDTH = "560px"


def widgets():
    try:
        import ipywidgets
    except ImportError:  # pragma: no cover - the message is the point
        raise ImportError("rsjax.explore needs ipywidgets: pip install 'rsjax[explore]'") from None
    return ipywidgets


def offered(slider) -> tuple:
    """The values a SelectionSlider offers (its options are (label, value) pairs)."""
    return tuple(o[1] for o in slider.options)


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


def _png(fig) -> bytes:
    buf = io.BytesIO()
    # the fastest zlib level: a larger PNG costs less than compressing it harder on every move
    fig.savefig(buf, format="png", dpi=DPI, pil_kwargs={"compress_level": 1})
    return buf.getvalue()


class View:
    """The widgets of one explorer (``widget``, the whole page) at the first Settings ``s``.
    on_move() is called when a slider moves (unless muted); on_click(k_u, k_v) when the heatmap is
    clicked inside its plot."""

    def __init__(self, s: Settings, on_move: Callable[[], None], on_click: Callable[[float, float], None]):
        from matplotlib.figure import Figure

        from .._plot._explore import Panels

        w = widgets()
        self._on_move, self._on_click = on_move, on_click
        self._muted = False
        self.sliders = {
            name: _slider(w, sl.label, sl.values([getattr(s, name)]), getattr(s, name))
            for name, sl in SLIDERS.items()
        }
        self.sliders["count"] = _slider(w, "count", tuple(sorted(set(COUNTS) | {s.count})), s.count)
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
        self._panels = Panels(Figure(figsize=PANELS_INCHES, dpi=DPI))
        self.heat_view = None
        try:
            from ipyevents import Event
        except ImportError:  # the heatmap still shows; it only does not take clicks
            self._events = None
        else:
            self._events = Event(source=self.heat_image, watched_events=["click"])
            self._events.on_dom_event(self.click)
        controls = w.VBox(
            [*self.sliders.values(), self.status, self.numbers],
            layout=w.Layout(width=CONTROLS_WIDTH, min_width=CONTROLS_WIDTH),
        ).add_class("rsjax-controls")
        code = w.Accordion(children=[w.VBox([self.copy, self.code])], titles=("Settings as code",))
        self.widget = w.VBox([w.HBox([controls, self.heat_image]), self.panels, code]).add_class(
            "rsjax-explorer"
        )

    # ---- the sliders

    def _moved(self, change) -> None:
        if not self._muted:
            self._on_move()

    def values(self) -> dict:
        """The sliders' values (count an int, the others floats)."""
        return {k: (int(sl.value) if k == "count" else float(sl.value)) for k, sl in self.sliders.items()}

    def check(self, values: dict) -> None:
        """ValueError naming the first value no slider can take."""
        unknown = set(values) - set(self.sliders)
        if unknown:
            raise ValueError(
                f"{sorted(unknown)[0]}: not a slider of the explorer ({', '.join(self.sliders)})"
            )
        for k, v in values.items():
            if k == "count":
                counts = offered(self.sliders[k])
                if v not in counts:
                    raise ValueError(f"count: must be one of {', '.join(map(str, counts))}, got {v!r}")
            else:
                lo, hi = SLIDERS[k].lo, SLIDERS[k].hi
                if not (isinstance(v, (int, float)) and lo <= v <= hi):
                    raise ValueError(f"{k}: must be a number in [{lo:g}, {hi:g}], got {v!r}")

    def move(self, values: dict) -> None:
        """Set the sliders to these (checked) values without calling on_move."""
        self._muted = True
        try:
            for k, v in values.items():
                sl = self.sliders[k]
                if k != "count" and v not in offered(sl):
                    # a value off the grid joins the slider's options, so it is used exactly
                    sl.options = [(label(x), x) for x in SLIDERS[k].values(offered(sl) + (float(v),))]
                sl.value = float(v) if k != "count" else v
        finally:
            self._muted = False

    def click(self, event: dict) -> None:
        """The heatmap's click handler (ipyevents' event dict: ``dataX``, ``dataY``, the pixel in
        the image): on_click at the grid values nearest the point clicked, inside the plot only."""
        if self.heat_view is None or "dataX" not in event:
            return
        ax = self.heat_view.ax
        height = HEATMAP_INCHES[1] * DPI
        x, y = ax.transData.inverted().transform((float(event["dataX"]), height - float(event["dataY"])))
        (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
        if not (x0 <= x <= x1 and y0 <= y <= y1):
            return  # outside the plot: the colour bar, the labels
        # to the sliders' grid: a click is only as precise as the heatmap's pixels
        self._on_click(SLIDERS["k_u"].nearest(x), SLIDERS["k_v"].nearest(y))

    # ---- what the page shows

    def show_state(self, state: str, text: str, generation: int) -> None:
        self.status.value = _page.status(state, text, generation)

    def show_code(self, s: Settings) -> None:
        self.code.value = f"# Python\n{s.python_call()}\n# sweep TOML\n{s.toml()}"
        self.copy.value = _page.copy_buttons(s)

    def draw(self, ans: Answer, heatmap: Heatmap | None) -> float:
        """Draw an answer (and the heatmap's marker of its point); returns the seconds it took."""
        t0 = time.perf_counter()
        self._panels.update(ans)
        self.panels.value = _png(self._panels.fig)
        self.numbers.value = _page.numbers(ans)
        if heatmap is not None:
            self.draw_heatmap(heatmap, ans.settings)
        return time.perf_counter() - t0

    def draw_heatmap(self, heatmap: Heatmap, s: Settings) -> None:
        from matplotlib.figure import Figure

        from .._plot._explore import HeatmapView

        if self.heat_view is None or self.heat_view.heat is not heatmap:
            self.heat_view = HeatmapView(Figure(figsize=HEATMAP_INCHES, dpi=DPI), heatmap)
        self.heat_view.update((s.k_u, s.k_v), heatmap.differs(s))
        self.heat_image.value = _png(self.heat_view.fig)
        self.heat_image.layout.display = None

    def close(self) -> None:
        self.widget.close()
