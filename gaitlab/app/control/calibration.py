"""The Hardware tab's calibration panel on top of a control handle.

:class:`CalibrationAccess` implements :class:`gaitlab.app.web.calibration_panel.CalibrationControl`
with the requests any control handle offers (in this process or across the channel): the
calibration in force and its file, the mode and the commanded pose from the newest snapshot,
jogs and calibration changes as runner commands (executed between ticks; a change rebases the
held pose, so no servo moves), and the atomic save done where the backend lives.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from gaitlab.app.modes import Command
from gaitlab.backends.base import BackendStatus

__all__ = ["CalibrationAccess"]


class CalibrationAccess:
    """Args: control: a :class:`~gaitlab.app.control.LocalControl` or
    :class:`~gaitlab.app.control.ControlProcess` with a serial backend."""

    def __init__(self, control: Any) -> None:
        self._control = control

    def calibration(self) -> Any:
        return self._control.calibration()[0]

    def calibration_path(self) -> Path:
        return Path(self._control.calibration()[1])

    def status(self) -> BackendStatus:
        return self._control.status

    def mode(self) -> str:
        snap = self._control.latest
        return "starting" if snap is None else snap.mode.value

    def q_commanded(self) -> np.ndarray:
        snap = self._control.latest
        return np.zeros((4, 3)) if snap is None else snap.q_target

    def set_jog(self, offsets: np.ndarray) -> None:
        self._control.set_jog(offsets)

    def apply_calibration(self, cal: Any) -> None:
        self._control.submit(Command.SET_CALIBRATION, cal)

    def save_calibration(self, cal: Any) -> Path:
        return Path(self._control.save_calibration(cal))
