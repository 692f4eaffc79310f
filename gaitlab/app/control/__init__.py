"""The control loop as a process of its own, and the UI's handle on it (issue 12)."""

from gaitlab.app.control.client import ControlLost, ControlProcess, LocalControl
from gaitlab.app.control.config import BackendInfo, ControlConfig

__all__ = ["BackendInfo", "ControlConfig", "ControlLost", "ControlProcess", "LocalControl"]
