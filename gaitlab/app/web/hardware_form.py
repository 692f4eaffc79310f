"""One browser's Hardware tab controls: Arm, Clear e-stop, the port and Reconnect.

Each browser builds its own (viser's per-client GUI inside the shared tab), disabled while
another browser holds control. Stopping stays shared and works for everyone, always: the
E-STOP above the tabs and Disarm in the tab's Safety folder.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import viser

__all__ = ["HardwareForm"]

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
