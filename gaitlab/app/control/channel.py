"""The typed channel between the UI process and the control process.

One duplex pipe carries requests (UI -> control) and their replies, strictly in turn: the UI
side sends ``(Op, argument)`` and waits for ``(Reply, value)``. State flows out only when the UI
asks for it (:attr:`Op.VIEW`, at the UI's rate): the control process sends its newest snapshot,
never a queue of old ones, so a slow UI never makes anything grow. Every request counts as a
heartbeat for the control process's :class:`UiWatchdog`.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from gaitlab.app.runner import RunnerSnapshot
from gaitlab.backends.base import BackendStatus

__all__ = ["ControlView", "Op", "Reply", "UiWatchdog", "WatchdogAction"]


class Op(str, enum.Enum):
    """A request from the UI process (the argument's type in brackets)."""

    HEARTBEAT = "heartbeat"
    """[None] Nothing but "the UI is alive"."""
    WATCH = "watch"
    """[None] The UI is up: from now on its silence counts (see :class:`UiWatchdog`)."""
    VIEW = "view"
    """[None] -> :class:`ControlView`: the newest snapshot and the backend's status."""
    HISTORY = "history"
    """[None] -> (times, phases, stance flags) of the recent ticks (see Runner.history)."""
    SET_PARAMS = "set_params"
    """[(GaitParams, sent_at)] Validate and queue new parameters; a refusal is raised back."""
    COMMAND = "command"
    """[(Command, argument)] A runner command (pause, arm, jog, ...)."""
    SET_SPEED = "set_speed"
    """[float] Simulation speed factor."""
    CALIBRATION = "calibration"
    """[None] -> (Calibration, path) of a serial backend."""
    SAVE_CALIBRATION = "save_calibration"
    """[Calibration] Write it atomically to the calibration path -> the path."""
    SHUTDOWN = "shutdown"
    """[None] Stop the loop, e-stop hardware, close the backend, exit."""


class Reply(str, enum.Enum):
    OK = "ok"
    ERROR = "error"
    """The value is (exception class name, message)."""


@dataclass(frozen=True)
class ControlView:
    """What the UI reads of the control process at its own rate."""

    snapshot: RunnerSnapshot | None
    status: BackendStatus
    speed: float
    """Simulation speed factor in force."""
    param_latency: float | None
    """Wall time [s] from the UI sending the last parameters to the first tick using them."""
    ui_watchdog_trips: int
    """Times the control process stopped the robot because the UI went silent."""
    ui_lost: str
    """Why the control process last stopped the robot for the UI ("" if never)."""
    gc_pause_max: float = 0.0
    """Longest pause [s] of the garbage collector in the control process since the loop
    started: it holds every thread there, the loop and the serial link's included."""
    gc_frozen: int = 0
    """Objects the control process froze out of the collector's reach once built."""


class WatchdogAction(enum.Enum):
    NONE = "none"
    SAFE = "safe"
    """Stop the robot: pause the gait (simulator) or hold and disarm (hardware)."""
    EXIT = "exit"
    """The UI is gone: stop, release the backend, exit."""


class UiWatchdog:
    """The control process's watch on the UI (pure: time is passed in).

    Args:
        hang_timeout: silence [s] after which the robot is made safe (once per silence).
        exit_timeout: silence [s] after which the UI counts as gone.
    """

    def __init__(self, now: float, *, hang_timeout: float = 0.15, exit_timeout: float = 5.0):
        if not 0.0 < hang_timeout < exit_timeout:
            raise ValueError("need 0 < hang_timeout < exit_timeout")
        self.hang_timeout = hang_timeout
        self.exit_timeout = exit_timeout
        self._last = now
        self._tripped = False
        self.watching = False
        """Silence counts only once the UI said it is up (:meth:`watch`): while it builds its
        page it may hold its interpreter for longer than ``hang_timeout`` (loading meshes)."""
        self.trips = 0

    def watch(self, now: float) -> None:
        """The UI is up: watch it from now on."""
        self.watching = True
        self.seen(now)

    def seen(self, now: float) -> None:
        """A request arrived."""
        self._last = now
        self._tripped = False

    def silence(self, now: float) -> float:
        return now - self._last

    def check(self, now: float) -> WatchdogAction:
        """What to do now: SAFE once when the silence passes ``hang_timeout``, EXIT after
        ``exit_timeout``."""
        if not self.watching:
            return WatchdogAction.NONE
        quiet = now - self._last
        if quiet > self.exit_timeout:
            return WatchdogAction.EXIT
        if quiet > self.hang_timeout and not self._tripped:
            self._tripped = True
            self.trips += 1
            return WatchdogAction.SAFE
        return WatchdogAction.NONE
