"""The runner's modes and commands, as data: which mode may follow which, and which command
is accepted in which mode.

The control loop (:class:`gaitlab.app.runner.Runner`) changes mode only through
:data:`TRANSITIONS` (anything else is a programming error and raises), and it executes a
command only when :func:`refusal` finds no reason against it; a refused command changes
nothing and its reason is shown. Both tables are tested exhaustively.

Modes::

    DISARMED --arm--> STANDING_UP --1 s--> RUNNING --pause--> PAUSING --stride 0--> PAUSED
                                              ^                  |                    |
                                              +------resume------+-------resume-------+
    any moving mode --fall--> FALLEN --reset--> STANDING_UP
    any mode --disarm / e-stop / link lost (hardware)--> DISARMED

Stopping is always possible: PAUSE, HOLD, DISARM and ESTOP are accepted in every mode where
they make sense, and never refused for lack of control of the page (that is the UI's rule).
"""

from __future__ import annotations

import enum
from typing import Any

__all__ = ["TRANSITIONS", "Command", "CommandMethods", "RunMode", "allowed_modes", "refusal"]


class RunMode(str, enum.Enum):
    """What the control loop is doing."""

    STANDING_UP = "standing_up"
    """The body rises to the requested height (sim), or the joints blend from the measured
    pose to the standing pose (hardware)."""
    RUNNING = "running"
    """The gait runs (its stride may be ramping up)."""
    PAUSING = "pausing"
    """The stride shrinks to a standing pose; then PAUSED."""
    PAUSED = "paused"
    """The gait is frozen in a standing pose; calibration jogs apply here."""
    FALLEN = "fallen"
    """The robot fell (tilt, height, body contact): the gait stopped until a reset."""
    DISARMED = "disarmed"
    """Hardware not armed (or e-stopped, or the link is down): nothing moves; the targets
    track the measured pose."""


M = RunMode  # short name for the tables
TRANSITIONS: dict[RunMode, frozenset[RunMode]] = {
    M.STANDING_UP: frozenset({M.STANDING_UP, M.RUNNING, M.PAUSING, M.PAUSED, M.FALLEN, M.DISARMED}),
    M.RUNNING: frozenset({M.STANDING_UP, M.PAUSING, M.PAUSED, M.FALLEN, M.DISARMED}),
    M.PAUSING: frozenset({M.STANDING_UP, M.RUNNING, M.PAUSED, M.FALLEN, M.DISARMED}),
    M.PAUSED: frozenset({M.STANDING_UP, M.RUNNING, M.FALLEN, M.DISARMED}),
    M.FALLEN: frozenset({M.STANDING_UP, M.RUNNING, M.DISARMED}),
    M.DISARMED: frozenset({M.STANDING_UP, M.RUNNING, M.DISARMED}),
}
"""Mode -> the modes that may follow it. STANDING_UP -> PAUSING is a pause during the stand-up
(the stride then stays at zero); STANDING_UP -> PAUSED and RUNNING -> PAUSED are the
immediate hold (UI lost on hardware); RUNNING follows DISARMED and FALLEN directly when the
stand-up time is 0; STANDING_UP -> STANDING_UP and DISARMED -> DISARMED are resets."""


class Command(str, enum.Enum):
    """What the runner can be told to do (executed in the control thread, between ticks)."""

    RESET = "reset"
    """Back to the start pose (stand up again), keeping the parameters."""
    PAUSE = "pause"
    """Shrink the stride to a standing pose, then freeze the gait."""
    RESUME = "resume"
    """Walk again after a pause (a calibration jog returns to zero first)."""
    HOLD = "hold"
    """Freeze the current joint targets at once (no stride ramp): the robot holds still."""
    ARM = "arm"
    """Arm the hardware; the stand-up starts from the measured pose."""
    DISARM = "disarm"
    """Disarm the hardware."""
    ESTOP = "estop"
    """Emergency stop (latched by the firmware)."""
    CLEAR_ESTOP = "clear_estop"
    """Clear a latched e-stop; the robot stays disarmed."""
    RECONNECT = "reconnect"
    """Reopen the hardware link (argument: a device path or None for the same one)."""
    SET_JOG = "set_jog"
    """Calibration: joint offsets (4, 3) [rad] added to the held pose while paused."""
    SET_CALIBRATION = "set_calibration"
    """Hardware: use another servo calibration; the held pose is rebased (no motion)."""


_ALL = frozenset(RunMode)
ALLOWED: dict[Command, frozenset[RunMode]] = {
    Command.RESET: _ALL,
    Command.PAUSE: _ALL,  # the STOP button: always accepted (nothing to do where nothing moves)
    Command.RESUME: frozenset({M.STANDING_UP, M.RUNNING, M.PAUSING, M.PAUSED}),
    Command.HOLD: _ALL,
    Command.ARM: frozenset({M.DISARMED}),
    Command.DISARM: _ALL,
    Command.ESTOP: _ALL,
    Command.CLEAR_ESTOP: frozenset({M.DISARMED}),
    Command.RECONNECT: frozenset({M.DISARMED}),
    Command.SET_JOG: frozenset({M.PAUSED}),
    Command.SET_CALIBRATION: frozenset({M.PAUSED, M.DISARMED}),
}
"""Command -> the modes in which it is accepted."""

_WHY: dict[RunMode, str] = {
    M.STANDING_UP: "the robot is standing up",
    M.RUNNING: "the gait is running (pause first)",
    M.PAUSING: "the gait is stopping (wait until paused)",
    M.PAUSED: "the gait is paused",
    M.FALLEN: "the robot fell (press Reset)",
    M.DISARMED: "the robot is disarmed (arm first)",
}
_HARDWARE_ONLY = frozenset(
    {Command.ARM, Command.CLEAR_ESTOP, Command.RECONNECT, Command.SET_CALIBRATION}
)


def allowed_modes(command: Command) -> frozenset[RunMode]:
    """The modes in which ``command`` is accepted."""
    return ALLOWED[command]


def refusal(command: Command, mode: RunMode, *, hardware: bool) -> str | None:
    """Why ``command`` is refused in ``mode``, or None when it may run.

    Args:
        hardware: the backend needs arming (a real robot or the emulator).
    """
    if command in _HARDWARE_ONLY and not hardware:
        return f"{command.value}: only for hardware (a simulated robot needs no arming or link)"
    if mode not in ALLOWED[command]:
        if command is Command.ARM:
            return "arm: already armed"
        return f"{command.value}: not while {_WHY[mode]}"
    return None


class CommandMethods:
    """One method per command, on top of :meth:`submit` (the runner, and the UI's handles on
    it in this process or in the control process)."""

    def submit(self, command: Command, arg: object = None) -> None:
        raise NotImplementedError

    def pause(self) -> None:
        """Stop walking: the stride shrinks to a standing pose, then the gait freezes."""
        self.submit(Command.PAUSE)

    def resume(self) -> None:
        """Continue the gait after a pause."""
        self.submit(Command.RESUME)

    def reset(self) -> None:
        """Back to the start pose (stand-up again), keeping the current parameters."""
        self.submit(Command.RESET)

    def hold(self) -> None:
        """Freeze the joint targets at once, mid-stride if need be (the UI was lost)."""
        self.submit(Command.HOLD)

    def arm(self) -> None:
        """Arm the hardware; the stand-up then starts from the measured pose."""
        self.submit(Command.ARM)

    def disarm(self) -> None:
        """Disarm the hardware (a simulator has nothing to disarm)."""
        self.submit(Command.DISARM)

    def estop(self) -> None:
        """Emergency stop: executed at the start of the next tick, before anything else."""
        self.submit(Command.ESTOP)

    def clear_estop(self) -> None:
        """Clear a latched e-stop; the robot stays disarmed."""
        self.submit(Command.CLEAR_ESTOP)

    def reconnect(self, device: str | None = None) -> None:
        """Reopen the hardware link (the robot stays disarmed until armed again). The control
        loop keeps ticking while the backend connects; ``latest.state`` and the backend's
        status show the link as it is."""
        self.submit(Command.RECONNECT, device)

    def set_jog(self, offsets: Any) -> None:
        """Calibration: joint offsets (4, 3) [rad] added to the held pose while paused (moved
        at the runner's ``JOG_SPEED``). Refused (with the reason shown) unless paused.

        Raises:
            GaitlabError: non-finite offsets or any larger than the runner's ``MAX_JOG`` [rad].
        """
        self.submit(Command.SET_JOG, offsets)
