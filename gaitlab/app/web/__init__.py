"""The web tuning app (viser): the robot and its foot trajectories in the browser, every
parameter a slider, presets, teleop. :class:`GaitlabApp` is the entry point.

The app is imported on first use (PEP 562), so that light modules of this package (the access
policy, used to build ``gaitlab serve --help``) do not pull in viser and the simulator.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from gaitlab.app.web.app import GaitlabApp
    from gaitlab.app.web.lock import ControlLock

__all__ = ["ControlLock", "GaitlabApp"]


def __getattr__(name: str) -> Any:
    if name == "GaitlabApp":
        from gaitlab.app.web.app import GaitlabApp

        return GaitlabApp
    if name == "ControlLock":
        from gaitlab.app.web.lock import ControlLock

        return ControlLock
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
