"""The page's "Quality" tab: how good the gait in force is, measured, live.

Fed from the render thread (:meth:`QualityPanel.add`, every rendered frame, a few copies of
numbers) and refreshed a few times a second (:meth:`QualityPanel.refresh`): the figures of
:mod:`gaitlab.core.metrics` over a sliding window, a plot of measured against commanded forward
speed and a plot of roll and pitch. The control loop is not touched: it is sampled at the render
rate, which is plenty for a 2 s window (a trot cycle spans about 11 frames at 30 Hz).
"""

from __future__ import annotations

import collections
import math

import numpy as np
import viser

from gaitlab.app.quality import QualityRecorder
from gaitlab.app.runner import RunnerSnapshot
from gaitlab.app.web.plots import empty_strip_chart, strip_chart_x
from gaitlab.core.metrics import GaitMetrics

__all__ = ["QualityPanel"]

PLOT_SECONDS = 20.0
"""Time span of the quality plots [s]."""


def _fmt(value: float | None, unit: str = "", scale: float = 1.0, digits: int = 3) -> str:
    if value is None or not math.isfinite(value):
        return "not measured"
    return f"{value * scale:.{digits}g}{unit}"


def describe(m: GaitMetrics) -> str:
    """The figures as a compact markdown table."""
    rows = [
        ("speed (fwd, left)", f"{m.speed[0]:+.3f}, {m.speed[1]:+.3f} m/s"),
        ("commanded", f"{m.commanded_speed[0]:+.3f}, {m.commanded_speed[1]:+.3f} m/s"),
        ("speed ratio · error", f"{_fmt(m.speed_ratio)} · {m.speed_error:.3f} m/s"),
        ("yaw rate · error", f"{math.degrees(m.yaw_rate):+.1f} °/s · "
         f"{_fmt(m.yaw_rate_error, ' °/s', math.degrees(1.0))}"),
        ("roll · pitch RMS", f"{math.degrees(m.roll_rms):.2f}° · {math.degrees(m.pitch_rms):.2f}°"),
        ("height RMS", f"{m.height_rms * 1000:.1f} mm"),
        ("foot slip", _fmt(m.foot_slip, " m/s")),
        ("cost of transport", _fmt(m.cost_of_transport)),
        ("duty factor", "not measured" if m.duty_factor is None
         else " ".join(f"{d:.2f}" for d in m.duty_factor)),
        ("phase error", _fmt(m.phase_error, "°", math.degrees(1.0))),
    ]  # fmt: skip
    lines = [f"| over the last {m.seconds:.1f} s | |", "|---|---|"]
    lines += [f"| {k} | {v} |" for k, v in rows]
    if m.fell:
        lines.append("| **fell** | within the window |")
    return "\n".join(lines)


class QualityPanel:
    """The Quality tab's widgets; build it inside the tab's context."""

    def __init__(
        self,
        gui: viser.GuiApi,
        *,
        render_rate: float,
        has_contacts: bool,
        mass: float | None = None,
    ) -> None:
        self._recorder = QualityRecorder(render_rate, has_contacts=has_contacts, mass=mass)
        self._md = gui.add_markdown("Measuring… (the gait must run at full stride for 0.5 s)")
        points = int(PLOT_SECONDS * 5) + 1
        self._history: collections.deque[tuple[float, ...]] = collections.deque(maxlen=points)
        self._speed_plot = gui.add_uplot(
            data=empty_strip_chart(2),
            series=(
                {"label": "t - now [s]"},
                {"label": "measured [m/s]", "stroke": "#2a7de1", "width": 2},
                {"label": "commanded [m/s]", "stroke": "#888888", "width": 1.5, "dash": [6, 4]},
            ),
            scales={"x": strip_chart_x(PLOT_SECONDS), "y": {"auto": True}},
            title="Forward speed, measured against commanded",
            aspect=2.0,
        )
        self._attitude_plot = gui.add_uplot(
            data=empty_strip_chart(2),
            series=(
                {"label": "t - now [s]"},
                {"label": "roll [°]", "stroke": "#e6503c", "width": 1.5},
                {"label": "pitch [°]", "stroke": "#5abe5a", "width": 1.5},
            ),
            scales={"x": strip_chart_x(PLOT_SECONDS), "y": {"auto": True}},
            title="Body roll and pitch",
            aspect=2.0,
        )
        self.latest: GaitMetrics | None = None
        """The figures of the last refresh (None while measuring)."""
        self._last: tuple[float, float, float] | None = None

    def add(self, snap: RunnerSnapshot) -> None:
        """Record one rendered frame's snapshot."""
        if self._history and snap.t < self._history[-1][0]:
            self._history.clear()  # reset: the plots start again
        self._recorder.add(snap)
        rpy = snap.state.rpy
        self._last = (snap.t, math.degrees(rpy[0]), math.degrees(rpy[1]))

    def refresh(self) -> None:
        """Recompute the figures and redraw (a few times per second)."""
        m = self._recorder.measure()
        self.latest = m
        if m is None or self._last is None:
            return
        self._md.content = describe(m)
        t, roll, pitch = self._last
        self._history.append((t, m.speed[0], m.commanded_speed[0], roll, pitch))
        if len(self._history) < 2:
            return
        h = np.array(self._history)
        ago = h[:, 0] - h[-1, 0]  # a strip chart (gaitlab.app.web.plots: why)
        self._speed_plot.data = (ago, h[:, 1], h[:, 2])
        self._attitude_plot.data = (ago, h[:, 3], h[:, 4])
