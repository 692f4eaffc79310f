"""One browser's Drive tab widgets: Reset, the simulation speed, the teleop pad and its stride,
and whether its camera follows the robot.

Each browser builds its own (viser's per-client GUI, inside the shared Drive tab), like its
parameter widgets (:class:`~gaitlab.app.web.controls.ParamPanel`): while another browser holds
control they are disabled and show the holder's values (viser cannot disable a button group:
the teleop pad is hidden instead, with a line saying why). The camera checkbox is this
browser's view only and never disabled. The STOP button stays shared: it works for everyone,
always.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

import viser

__all__ = ["TELEOP_MOVES", "TELEOP_TURNS", "DrivePanel"]

TELEOP_MOVES: dict[str, float] = {
    "◀ left": 90.0,
    "▲ forward": 0.0,
    "▼ back": 180.0,
    "▶ right": -90.0,
}
"""Teleop pad: button -> direction of travel [deg]."""
TELEOP_TURNS: dict[str, int] = {"⟲ turn left": 1, "⟳ turn right": -1}
"""Teleop pad: button -> turn direction d."""
TELEOP_STRIDE_RANGE = (0.0, 0.12, 0.005)
"""Teleop stride slider: min, max, step [m]."""

Handler = Callable[[viser.GuiEvent], None]


class DrivePanel:
    """The Drive tab widgets of one browser.

    Args:
        gui: the browser's own GUI (``client.gui``), inside the Drive tab.
        stride: the teleop stride shown first [m].
        speed: the simulation speed shown first, or None for a robot in real time (no slider).
        on_reset, on_speed, on_move, on_turn, on_stride: called (on viser's thread pool) for a
            user's click or edit; a programmatic :meth:`show` calls none of them.
    """

    def __init__(
        self,
        gui: viser.GuiApi,
        *,
        stride: float,
        speed: float | None,
        on_reset: Handler,
        on_speed: Handler,
        on_move: Handler,
        on_turn: Handler,
        on_stride: Handler,
    ) -> None:
        self._showing = threading.local()
        with gui.add_folder("Run"):
            self.reset = gui.add_button("Reset", icon=viser.Icon.REFRESH)
            self.follow = gui.add_checkbox(
                "Camera follows the robot",
                initial_value=True,
                hint="This browser's camera only",
            )
            self.speed = None
            if speed is not None:
                self.speed = gui.add_slider(
                    "Simulation speed [x]", min=0.1, max=2.0, step=0.05, initial_value=speed
                )
        with gui.add_folder("Teleop"):
            self.pad_note = gui.add_markdown(
                "*The teleop pad is for the browser holding control.*", visible=False
            )
            self.move = gui.add_button_group("Move", tuple(TELEOP_MOVES))
            self.turn = gui.add_button_group("Turn", tuple(TELEOP_TURNS))
            low, high, step = TELEOP_STRIDE_RANGE
            self.stride = gui.add_slider(
                "Teleop stride [m]",
                min=low,
                max=high,
                step=step,
                initial_value=min(max(stride, low), high),
            )
        self.reset.on_click(on_reset)
        self.move.on_click(on_move)
        self.turn.on_click(on_turn)
        if self.speed is not None:
            self.speed.on_update(self._user(on_speed))
        self.stride.on_update(self._user(on_stride))

    def _controls(self) -> tuple[Any, ...]:
        """The widgets that can be disabled and change the robot (the camera checkbox does
        not; the pad's button groups cannot be disabled)."""
        widgets = (self.reset, self.stride)
        return widgets if self.speed is None else (*widgets, self.speed)

    def set_enabled(self, enabled: bool) -> None:
        """Enable the controls (this browser may drive) or disable them (it watches)."""
        for handle in self._controls():
            if handle.disabled == enabled:
                handle.disabled = not enabled
        for handle in (self.move, self.turn):
            if handle.visible != enabled:
                handle.visible = enabled
        if self.pad_note.visible == enabled:
            self.pad_note.visible = not enabled

    def show(self, *, stride: float | None = None, speed: float | None = None) -> None:
        """Show the values in force (the holder's), without calling the handlers."""
        self._showing.active = True
        try:
            if stride is not None and self.stride.value != stride:
                self.stride.value = stride
            if speed is not None and self.speed is not None and self.speed.value != speed:
                self.speed.value = speed
        finally:
            self._showing.active = False

    def _user(self, handler: Handler) -> Handler:
        """``handler`` for a user's edit only: setting ``.value`` from :meth:`show` also fires
        viser's update callbacks (on this thread), which must not echo back."""

        def forward(event: viser.GuiEvent) -> None:
            if not getattr(self._showing, "active", False):
                handler(event)

        return forward
