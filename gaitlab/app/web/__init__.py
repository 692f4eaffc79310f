"""The web tuning app (viser): the robot and its foot trajectories in the browser, every
parameter a slider, presets, teleop. :class:`GaitlabApp` is the entry point."""

from gaitlab.app.web.app import GaitlabApp
from gaitlab.app.web.lock import ControlLock

__all__ = ["ControlLock", "GaitlabApp"]
