"""The backend interface: anything that can execute joint targets at a fixed control rate.

A backend is built by the caller and passed in (to the runner, the experiments, the web app).
The kinematic backend, the PyBullet simulation and the serial hardware link all implement
:class:`Backend`; the runner never knows which one it drives.

Joint arrays are (4, 3) in gaitlab's leg order (RF, LF, RH, LH) and the URDF's sign
convention; the world frame is z up, the robot starts at the origin facing +x.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from gaitlab.core.legs import JOINTS_PER_LEG, NUM_LEGS
from gaitlab.errors import GaitlabError
from gaitlab.frozen import lazy_attribute
from gaitlab.robot.model import RobotModel

__all__ = [
    "Backend",
    "BackendError",
    "BackendStatus",
    "MeasuredRows",
    "RobotState",
    "measured_rows",
    "quat_to_rpy",
    "quat_to_rpy_rows",
    "rotation_matrix",
]


class BackendError(GaitlabError):
    """A backend cannot start, or lost the robot (simulator gone, link lost)."""


def quat_to_rpy(wxyz: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw [rad] (extrinsic x-y-z, i.e. R = Rz(yaw) Ry(pitch) Rx(roll))."""
    w, x, y, z = (float(v) for v in wxyz)
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.array([roll, pitch, yaw])


def quat_to_rpy_rows(wxyz: np.ndarray) -> np.ndarray:
    """(n, 3) roll, pitch, yaw [rad] of (n, 4) quaternions w, x, y, z: :func:`quat_to_rpy` of
    each row, vectorised (for a recorded window of poses)."""
    w, x, y, z = np.asarray(wxyz, dtype=float).T
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=1)


def rotation_matrix(wxyz: Sequence[float]) -> np.ndarray:
    """(3, 3) rotation matrix of the unit quaternion w, x, y, z."""
    w, x, y, z = wxyz
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _vec(n: int) -> np.ndarray:
    return np.zeros(n)


@dataclass(frozen=True)
class RobotState:
    """What a backend measured at the end of a control tick."""

    t: float
    """Backend time [s]: simulated time for a simulator, wall-clock time for hardware."""
    q: np.ndarray
    """(4, 3) measured joint angles [rad]."""
    base_position: np.ndarray = field(default_factory=lambda: _vec(3))
    """(3,) base (body link) origin in the world frame [m]."""
    base_orientation: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    """(4,) base orientation, quaternion w, x, y, z (world from body)."""
    base_linear_velocity: np.ndarray = field(default_factory=lambda: _vec(3))
    """(3,) base velocity in the world frame [m/s]."""
    base_angular_velocity: np.ndarray = field(default_factory=lambda: _vec(3))
    """(3,) base angular velocity in the world frame [rad/s]."""
    orientation_valid: bool = True
    """False when ``base_orientation`` and ``base_angular_velocity`` are placeholders, not
    measurements (hardware without an IMU reading): feedback must not act on them."""
    foot_contact: np.ndarray = field(default_factory=lambda: np.zeros(NUM_LEGS, dtype=bool))
    """(4,) True where the foot touches the ground."""
    body_contact: bool = False
    """True if a link other than a foot (the body, a thigh, ...) touches the ground."""
    joint_velocity: np.ndarray | None = None
    """(4, 3) measured joint velocities [rad/s], or None where the backend cannot measure them."""
    joint_torque: np.ndarray | None = None
    """(4, 3) joint torques the motors applied [N m], or None where not measured."""
    foot_velocity: np.ndarray | None = None
    """(4, 3) velocity of each foot's lowest point (where it touches the ground) in the world
    frame [m/s], or None where not measured. Zero horizontal speed in contact means no slip."""
    battery_voltage: float | None = None
    """Battery voltage [V] where the hardware reports it."""
    faults: tuple[str, ...] = ()
    """Active fault flags reported by the hardware (names), empty when all is well."""

    @lazy_attribute
    def base_pose_floats(self) -> tuple[float, ...]:
        """The base pose as 7 Python floats: ``base_position`` x, y, z [m], then
        ``base_orientation`` w, x, y, z.

        For a control loop that reads the pose every tick (path length, fall detection): Python
        floats cost less there than numpy arrays, and a backend that measures floats (the
        simulation) hands them over without building the arrays at all.
        """
        return (*self.base_position.tolist(), *self.base_orientation.tolist())

    @property
    def rpy(self) -> np.ndarray:
        """(3,) roll, pitch, yaw of the base [rad]."""
        return quat_to_rpy(self.base_orientation)

    @property
    def joint_power(self) -> np.ndarray | None:
        """(12,) mechanical power tau * qdot per joint [W], or None if either is not measured."""
        if self.joint_torque is None or self.joint_velocity is None:
            return None
        return (self.joint_torque * self.joint_velocity).ravel()

    @classmethod
    def stack_measurements(cls, states: Sequence[RobotState]) -> MeasuredRows:
        """What the gait-quality metrics read of ``states`` (a recorded window), one row per
        state, converted one state at a time; a subclass whose states convert faster together
        overrides it. Use :func:`measured_rows`, which picks the states' own class."""
        return MeasuredRows(
            foot_contact=np.array([state.foot_contact for state in states], dtype=bool),
            foot_velocity=_rows([state.foot_velocity for state in states]),
            joint_power=_rows([state.joint_power for state in states]),
        )


class MeasuredRows(NamedTuple):
    """The per-tick measurements of a window of states (:func:`measured_rows`)."""

    foot_contact: np.ndarray
    """(n, 4) bool."""
    foot_velocity: np.ndarray | None
    """(n, 4, 3) [m/s], or None if a state does not measure it."""
    joint_power: np.ndarray | None
    """(n, 12) [W], or None if a state does not measure it."""


def measured_rows(states: Sequence[RobotState]) -> MeasuredRows:
    """:meth:`RobotState.stack_measurements` of ``states``, by their class when they share one
    (a simulation's states convert in one pass), else one by one."""
    kind = type(states[0]) if states else RobotState
    if any(type(state) is not kind for state in states):
        kind = RobotState
    return kind.stack_measurements(states)


def _rows(values: list[np.ndarray | None]) -> np.ndarray | None:
    """The values stacked (one row per state), or None if any state lacks the quantity."""
    if any(value is None for value in values):
        return None
    return np.array(values)


@dataclass(frozen=True)
class BackendStatus:
    """Safety and link state of a backend, for the UI. Simulators are always armed."""

    armed: bool = True
    """Joint targets are being executed."""
    estopped: bool = False
    """The emergency stop is latched (until cleared)."""
    link_ok: bool = True
    """The link to the robot is alive (always True for simulators)."""
    message: str = ""
    """Human-readable state ("armed", "link lost: no telemetry for 120 ms", ...)."""
    stats: dict[str, float] = field(default_factory=dict)
    """Link statistics (round-trip time, CRC errors, ...), empty for simulators."""


class Backend(ABC):
    """Executes joint targets for one robot at a fixed control period :attr:`dt`.

    Lifecycle: build, :meth:`reset` to a pose, then :meth:`step` once per control tick, then
    :meth:`close` (or use the backend as a context manager).
    """

    #: Short name for messages and the UI ("kinematic", "sim", "serial").
    name: str = "backend"
    #: True if the backend simulates or measures real dynamics (the body can move, fall).
    has_physics: bool = False
    #: True if :meth:`reset` can place the robot anywhere (simulators). Hardware cannot: its
    #: reset only reads the measured pose, and the runner starts every motion from there.
    teleports: bool = True
    #: True if targets are executed only after :meth:`arm` (hardware).
    needs_arming: bool = False

    def __init__(self, model: RobotModel, *, dt: float) -> None:
        if not dt > 0:
            raise BackendError(f"dt: control period must be positive, got {dt}")
        self.model = model
        self.dt = float(dt)

    @abstractmethod
    def reset(self, q: np.ndarray, *, base_height: float) -> RobotState:
        """Put the robot at rest in joint pose ``q`` (4, 3), body origin ``base_height`` m above
        the ground at the world origin, facing +x. Returns the measured state."""

    @abstractmethod
    def step(self, q_target: np.ndarray) -> RobotState:
        """Command ``q_target`` (4, 3) [rad], advance one control period, return the state."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release the simulator / port. Idempotent."""

    # Safety controls. Simulators have nothing to arm: these are no-ops there. Hardware
    # backends override them; they are called from the control thread only.

    def arm(self) -> None:  # noqa: B027 - optional hook
        """Start executing targets (hardware: from the measured pose)."""

    def disarm(self) -> None:  # noqa: B027 - optional hook
        """Stop executing targets; the hardware holds or relaxes as its firmware defines."""

    def estop(self) -> None:  # noqa: B027 - optional hook
        """Emergency stop: latch, remove drive, refuse targets until :meth:`clear_estop`."""

    def clear_estop(self) -> None:  # noqa: B027 - optional hook
        """Clear a latched emergency stop (the robot stays disarmed)."""

    def reconnect(self, device: str | None = None) -> None:  # noqa: B027 - optional hook
        """Reopen the link to the robot (to ``device`` if given) without blocking the caller;
        :attr:`status` tells when it is up. The robot is disarmed afterwards."""

    @property
    def status(self) -> BackendStatus:
        """Safety and link state."""
        return BackendStatus(message=f"{self.name}: always armed")

    def __enter__(self) -> Backend:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def _check_target(self, q_target: np.ndarray) -> np.ndarray:
        q = np.asarray(q_target, dtype=float)
        self._checked_target_values(q)
        return q

    def _checked_target_values(self, q_target: np.ndarray) -> list[float]:
        """The 12 joint targets of ``q_target`` (4, 3) as Python floats, leg by leg (what a
        simulator's or a link's API takes), after the checks of :meth:`_check_target`."""
        q = np.asarray(q_target, dtype=float)
        if q.shape != (NUM_LEGS, JOINTS_PER_LEG):
            raise BackendError(f"joint targets: expected shape (4, 3), got {q.shape}")
        # The four rows (the shape is checked) unpacked into one list: cheaper than q.ravel(),
        # which copies a view into a wider array (the generator's output), or a comprehension.
        r0, r1, r2, r3 = q.tolist()
        values = [*r0, *r1, *r2, *r3]
        # A sum of Python floats is NaN or infinite when a term is (cheaper than a numpy
        # reduction in the control loop); only then is the exact test needed (finite values
        # can overflow the sum).
        if not math.isfinite(sum(values)) and not np.isfinite(q).all():
            raise BackendError("joint targets: NaN or infinite values are never sent")
        return values
