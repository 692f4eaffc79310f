"""The Hardware tab (a part of :class:`~gaitlab.app.web.app.GaitlabApp`, kept in its own
module): :class:`HardwareTab` builds the shared part (Disarm, link statistics, the ghost, the
calibration session), :class:`HardwareForm` is one browser's Arm, Clear e-stop, port and
Reconnect.

Each browser builds its own form (viser's per-client GUI inside the shared tab), disabled while
another browser holds control. Stopping stays shared and works for everyone, always: the
E-STOP above the tabs and Disarm in the tab's Safety folder.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import viser

from gaitlab.app.control.calibration import CalibrationAccess
from gaitlab.app.web.calibration_panel import CalibrationPanel
from gaitlab.app.web.callbacks import guarded

if TYPE_CHECKING:
    from gaitlab.app.web.app import GaitlabApp

__all__ = ["HardwareForm", "HardwareTab"]

Handler = Callable[[viser.GuiEvent, "HardwareForm"], None]


class HardwareForm:
    """The arming and connection controls of one browser.

    Args:
        gui: the browser's own GUI (``client.gui``), inside the Hardware tab.
        device: the port shown first.
        on_arm, on_clear_estop, on_reconnect: called with the event and this form.
    """

    def __init__(
        self,
        gui: viser.GuiApi,
        device: str,
        *,
        on_arm: Handler,
        on_clear_estop: Handler,
        on_reconnect: Handler,
    ) -> None:
        self.arm = gui.add_button("Arm (starts from the measured pose)", color="green")
        self.clear_estop = gui.add_button("Clear e-stop (stays disarmed)")
        self.port = gui.add_text("Port", initial_value=device)
        self.reconnect = gui.add_button("Reconnect")
        self.arm.on_click(lambda event: on_arm(event, self))
        self.clear_estop.on_click(lambda event: on_clear_estop(event, self))
        self.reconnect.on_click(lambda event: on_reconnect(event, self))

    def _controls(self) -> tuple[Any, ...]:
        return (self.arm, self.clear_estop, self.port, self.reconnect)

    def set_enabled(self, enabled: bool) -> None:
        """Enable the controls (this browser may drive) or disable them (it watches)."""
        for handle in self._controls():
            if handle.disabled == enabled:
                handle.disabled = not enabled


class HardwareTab:
    """The Hardware tab's shared part and its callbacks; mixed into :class:`GaitlabApp`."""

    def _build_hardware_tab(self: GaitlabApp, gui: viser.GuiApi) -> None:
        """The shared part: Disarm (everyone, like the E-STOP), the link statistics, the
        ghost and the calibration session; each browser's controls go into the folders."""
        self.scene.enable_ghost()
        self._safety_folder = gui.add_folder("Safety and connection")
        with self._safety_folder:
            disarm = gui.add_button("Disarm", hint="Stops the robot; works for everyone")
            disarm.on_click(self._on_disarm)
            self._link_md = gui.add_markdown("", order=1e9)  # below each browser's controls
        ghost = gui.add_checkbox("Show commanded pose (ghost)", initial_value=True)
        ghost.on_update(lambda e: self.scene.show_ghost(bool(e.target.value)))
        self._calibration_folder = gui.add_folder(
            "Calibration (paused, armed)", expand_by_default=False
        )
        with self._calibration_folder:
            self.calibration = CalibrationPanel(
                gui,
                CalibrationAccess(self.control),
                each_form=lambda action: self._for_each_browser(
                    lambda _c, w: action(w.calibration)
                ),
                may_control=self._may_control,
            )

    @guarded
    def _on_disarm(self: GaitlabApp, _event: viser.GuiEvent) -> None:
        self.control.disarm()  # anyone, always: stopping is never refused

    @guarded
    def _on_arm(self: GaitlabApp, event: viser.GuiEvent, _form: HardwareForm) -> None:
        self._command(event, self.control.arm)

    @guarded
    def _on_clear_estop(self: GaitlabApp, event: viser.GuiEvent, _form: HardwareForm) -> None:
        self._command(event, self.control.clear_estop)

    @guarded
    def _on_reconnect(self: GaitlabApp, event: viser.GuiEvent, form: HardwareForm) -> None:
        self._command(event, lambda: self.control.reconnect(str(form.port.value) or None))
