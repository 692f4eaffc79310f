"""The status line above the tabs: what the robot is doing and the one action that helps.

The issue it fixes: a fall, a refusal or a lost link was shown on the Status tab only, where the
user was not looking, and Run and Pause looked the same. Now one line, always visible, says
running / paused / fallen / disarmed / link lost / unreachable targets, and one button beside it
carries the action that helps in that state (Pause while walking, Run when paused, Reset after
a fall, Arm when disarmed, Reconnect when the link is lost, Clear e-stop when latched).

:func:`describe_status` is pure (snapshot in, text and action out), so the state table is
tested without a browser; the render thread posts its result every frame as the current state
(newest wins: a browser that missed frames shows the right line on the next one).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from gaitlab.app.runner import RunMode, RunnerSnapshot
from gaitlab.backends.base import BackendStatus
from gaitlab.core.gaits import GAIT_LABELS

__all__ = ["Action", "StatusView", "describe_status"]


class Action(str, enum.Enum):
    """What the status line's button does."""

    PAUSE = "Pause"
    RUN = "Run"
    RESET = "Reset"
    ARM = "Arm"
    RECONNECT = "Reconnect"
    CLEAR_ESTOP = "Clear e-stop"
    RESTART = "Restart control"


ACTION_COLORS: dict[Action, str] = {
    Action.PAUSE: "gray",
    Action.RUN: "green",
    Action.RESET: "orange",
    Action.ARM: "green",
    Action.RECONNECT: "orange",
    Action.CLEAR_ESTOP: "red",
    Action.RESTART: "red",
}
"""Button colour per action (viser colour names)."""


@dataclass(frozen=True)
class StatusView:
    """One rendering of the status line."""

    state: str
    """Short state word: "walking", "paused", "fallen", "disarmed", "link lost", ..."""
    markdown: str
    """The line as shown (markdown)."""
    action: Action
    """The button's action in this state."""

    @property
    def alarm(self) -> bool:
        """True when the state needs the user (fall, e-stop, link, disarmed)."""
        return self.state in ("fallen", "e-stop", "link lost", "disarmed", "error", "control lost")


def describe_status(
    snap: RunnerSnapshot,
    status: BackendStatus,
    *,
    needs_arming: bool,
    odometry: str = "",
    lost: str | None = None,
) -> StatusView:
    """The status line for ``snap``.

    Args:
        snap: the runner's newest snapshot.
        status: the backend's safety and link state.
        needs_arming: hardware (arming, e-stop and link apply).
        odometry: a note on how the body's motion is obtained (kinematic backend), or "".
        lost: why the control process is gone (then ``snap`` is its last state), or None.
    """
    if lost is not None:
        state, action = "control lost", Action.RESTART
        why = f"{lost}; the robot is not driven from this page (a restart starts it disarmed)"
    elif needs_arming and status.estopped:
        state, action, why = "e-stop", Action.CLEAR_ESTOP, "emergency stop latched"
    elif needs_arming and not status.link_ok:
        state, action, why = "link lost", Action.RECONNECT, status.message
    elif snap.mode == RunMode.FALLEN:
        state, action, why = "fallen", Action.RESET, f"{snap.fall} — press Reset"
    elif snap.mode == RunMode.DISARMED or (needs_arming and not status.armed):
        state, action, why = "disarmed", Action.ARM, status.message or "press Arm to start"
    elif snap.mode == RunMode.PAUSED:
        state, action, why = "paused", Action.RUN, "press Run to walk"
    elif snap.mode == RunMode.PAUSING:
        state, action, why = "stopping", Action.RUN, "the stride shrinks to a standing pose"
    elif snap.mode == RunMode.STANDING_UP:
        state, action, why = "standing up", Action.PAUSE, ""
    else:
        stopping = snap.amplitude < 1.0
        state = "walking" if not stopping else "changing stride"
        action, why = Action.PAUSE, ""
    icon = "⚠" if state in ("fallen", "e-stop", "link lost", "disarmed", "control lost") else "●"
    gait = GAIT_LABELS.get(snap.params.gait, snap.params.gait).split(" (")[0]
    parts = [
        f"{icon} **{state}**" + (f": {why}" if why else ""),
        f"t {snap.t:.1f} s",
        f"{gait} {snap.params.cycle_frequency:.2f} Hz",
        f"path {snap.path_length:.2f} m (straight {snap.distance:.2f} m)",
        f"heading {math.degrees(snap.heading):+.0f}°",
    ]
    if snap.ik_failures:
        parts.append(f"⚠ unreachable foot targets in {snap.ik_failures} ticks (Gait tab)")
    if snap.error:
        parts.append(f"⚠ {snap.error}")
        if state not in ("fallen", "e-stop", "link lost", "disarmed", "control lost"):
            state = "error"
    if odometry:
        parts.append(odometry)
    return StatusView(state=state, markdown=" · ".join(parts), action=action)
