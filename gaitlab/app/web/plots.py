"""The Status tab's live plots: oscillator phases and the gait diagram, one row per leg.

What the issue found and what this does instead:

* old and new history were drawn together after Reset (a 0-320 s axis with lines across): the
  runner clears its history on reset, and :meth:`LegPlots.clear` drops everything before a gait
  switch, so a plot shows one run of one gait;
* plot time did not match the status line: the runner records the backend's time, the same
  ``t`` as the status line;
* in trot two of four traces hid under the others (diagonal legs have equal phases): every leg
  has its own row (RF at the bottom), phases scaled into the row, stance bars filled down to the
  row's base (uPlot ``fillTo``) so fills never cover each other;
* legend values always read "--" (uPlot shows values under the cursor only): uPlot's legend is
  off and an HTML legend under each plot shows every leg's newest value, refreshed with the data;
* a plot on a tab not in view showed a stale one-second window beside its data, forever (found in a
  headless browser busy drawing the robot, every plot): viser 1.1 keeps a live plot's x range
  *relative* to its data (to keep a user's zoom) and, for a plot whose data slides along while the
  plot is not drawn, that relative window drifts off the data. The x axis is therefore time before
  the newest tick, over a fixed range (:data:`WINDOW_S`): a scrolling strip chart, which viser
  leaves alone (the legend shows the newest tick's time, the status line's ``t``).
"""

from __future__ import annotations

import html
import math
from typing import Any

import numpy as np
import viser

from gaitlab.core.legs import LEG_NAMES

__all__ = [
    "LEG_STROKES",
    "LegPlots",
    "MAX_POINTS",
    "WINDOW_S",
    "empty_strip_chart",
    "strip_chart_x",
]

LEG_STROKES = ("#e6503c", "#3c8ce6", "#f0aa28", "#5abe5a")
"""Trace colour per leg (RF, LF, RH, LH), the scene's leg colours."""
MAX_POINTS = 300
"""Points per series sent to the browser (the history is thinned to this)."""
ROW_HALF_HEIGHT = 0.42
"""Half the height of a leg's row used by its phase trace (rows are 1 apart)."""
STANCE_BAR = 0.8
"""Height of a stance bar in the gait diagram (rows are 1 apart)."""
WINDOW_S = 4.0
"""Seconds of history shown (the runner keeps 4 s at 300 Hz)."""


def strip_chart_x(seconds: float) -> dict[str, Any]:
    """uPlot's x scale of a strip chart: time before the newest sample [s], fixed to the last
    ``seconds`` (see the module notes: a sliding absolute axis goes stale in hidden tabs)."""
    return {"time": False, "auto": False, "range": [-float(seconds), 0.0]}


def empty_strip_chart(series: int) -> tuple[np.ndarray, ...]:
    """Data of a strip chart with ``series`` series and nothing in them yet (uPlot needs at
    least two x values)."""
    return (np.array([-1e-3, 0.0]), *(np.full(2, np.nan) for _ in range(series)))


def _legend(title: str, values: list[str]) -> str:
    cells = " ".join(
        f'<span style="color:{c};font-weight:600">■ {n}</span> {html.escape(v)}'
        for n, c, v in zip(LEG_NAMES, LEG_STROKES, values, strict=True)
    )
    return f'<div style="font-size:0.8em;padding:0 0.6em 0.6em">{title}: {cells}</div>'


def _plot(gui: viser.GuiApi, title: str, *, fill: bool) -> Any:
    series = []
    for k, (name, colour) in enumerate(zip(LEG_NAMES, LEG_STROKES, strict=True)):
        s: dict[str, Any] = {"label": name, "stroke": colour, "width": 1.5}
        if fill:
            s.update(fill=colour + "88", fillTo=float(k), width=1.0)
        series.append(s)
    return gui.add_uplot(
        data=empty_strip_chart(len(LEG_NAMES)),
        series=({"label": "t - now [s]"}, *series),
        scales={"x": strip_chart_x(WINDOW_S), "y": {"auto": False, "range": [-0.1, 4.1]}},
        legend={"show": False},
        title=title,
        aspect=2.0,
    )


class LegPlots:
    """The two plots and their legends; build inside the Status tab's context."""

    def __init__(self, gui: viser.GuiApi) -> None:
        self.phase_plot = _plot(
            gui, "Oscillator phase per leg (row: -π bottom … π top)", fill=False
        )
        self.phase_legend = gui.add_html(_legend("phase", ["--"] * 4))
        self.gait_plot = _plot(gui, "Gait diagram: stance bars per leg, RF bottom", fill=True)
        self.gait_legend = gui.add_html(_legend("now", ["--"] * 4))
        self._since = -math.inf
        self.span: tuple[float, float] | None = None
        """Backend times [s] of the oldest and newest tick plotted (None: nothing plotted)."""

    def clear(self, since: float) -> None:
        """Forget the history before backend time ``since`` [s] (reset, gait switch)."""
        self._since = since
        self.span = None
        self.phase_plot.data = empty_strip_chart(len(LEG_NAMES))
        self.gait_plot.data = empty_strip_chart(len(LEG_NAMES))

    @property
    def since(self) -> float:
        """Backend time [s] from which history is plotted."""
        return self._since

    def update(self, t: np.ndarray, phase: np.ndarray, stance: np.ndarray) -> None:
        """Plot the history: times (T,) [s], phases (T, 4) [rad], stance flags (T, 4)."""
        keep = t >= self._since
        if keep.any():
            keep &= t >= t[keep][-1] - WINDOW_S
        t, phase, stance = t[keep], phase[keep], stance[keep]
        if len(t) < 2:
            return
        step = max(1, len(t) // MAX_POINTS)
        t, phase, stance = t[::step], phase[::step], stance[::step]
        rows = np.arange(len(LEG_NAMES), dtype=float) + 0.5
        lifted = rows + ROW_HALF_HEIGHT * phase / math.pi
        bars = rows - 0.5 + STANCE_BAR * stance
        ago = t - t[-1]
        self.phase_plot.data = (ago, *lifted.T)
        self.gait_plot.data = (ago, *bars.T)
        self.span = (float(t[0]), float(t[-1]))
        newest = phase[-1]
        self.phase_legend.content = _legend("phase", [f"{v:+.2f} rad" for v in newest])
        self.gait_legend.content = _legend(
            f"t {t[-1]:.1f} s", ["stance" if s else "swing" for s in stance[-1]]
        )
