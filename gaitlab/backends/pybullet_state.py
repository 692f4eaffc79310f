"""PyBullet's readings of one control tick -> :class:`~gaitlab.backends.base.RobotState`.

The conversion of :class:`~gaitlab.backends.pybullet_backend.PyBulletBackend`, apart from the
scene: pose arithmetic on PyBullet's x, y, z, w quaternions (PyBullet's own
``multiplyTransforms`` works in single precision), the body link origin from the centre-of-mass
frame PyBullet reports, and :class:`PyBulletState`, which converts what most ticks never read
only when it is first read. Foot velocities are derived from the joint and base readings (the
leg chains' kinematics, :func:`foot_velocities`) instead of a fifth query per tick. Imports
neither PyBullet nor anything else heavy.

Why lazy: at 300 Hz the simulation's real-time loop publishes every state, yet the web page
looks at one in ten and only the gait-quality metrics read joint rates, torques, contacts and
foot velocities. Converting PyBullet's tuples to arrays cost more per tick than querying them.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from gaitlab.backends.base import RobotState
from gaitlab.core.leg_chains import LegChains
from gaitlab.core.leg_velocity import foot_point_velocities
from gaitlab.core.legs import JOINTS_PER_LEG, NUM_LEGS
from gaitlab.frozen import frozen_instance

__all__ = [
    "LegTables",
    "PyBulletState",
    "Quaternion",
    "Vector",
    "body_origin_state",
    "compose",
    "foot_velocities",
    "invert",
    "joint_arrays",
]

Vector = tuple[float, float, float]
Quaternion = tuple[float, float, float, float]
"""x, y, z, w as in PyBullet."""


def _quat_multiply(a: Quaternion, b: Quaternion) -> Quaternion:
    """Hamilton product a * b of x, y, z, w quaternions (double precision)."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    )


def _quat_rotate(q: Quaternion, v: Vector) -> Vector:
    """The vector v rotated by the unit quaternion q (x, y, z, w)."""
    x, y, z, w = q
    vx, vy, vz = v
    tx, ty, tz = 2 * (y * vz - z * vy), 2 * (z * vx - x * vz), 2 * (x * vy - y * vx)
    return (
        vx + w * tx + y * tz - z * ty,
        vy + w * ty + z * tx - x * tz,
        vz + w * tz + x * ty - y * tx,
    )


def compose(
    position_a: Vector, orientation_a: Quaternion, position_b: Vector, orientation_b: Quaternion
) -> tuple[Vector, Quaternion]:
    """The pose T_a * T_b, poses as (position, x-y-z-w quaternion)."""
    r = _quat_rotate(orientation_a, position_b)
    position = (position_a[0] + r[0], position_a[1] + r[1], position_a[2] + r[2])
    return position, _quat_multiply(orientation_a, orientation_b)


def invert(position: Vector, orientation: Quaternion) -> tuple[Vector, Quaternion]:
    """The pose T^-1, pose as (position, x-y-z-w quaternion)."""
    x, y, z, w = orientation
    inverse = (-x, -y, -z, w)
    r = _quat_rotate(inverse, position)
    return (-r[0], -r[1], -r[2]), inverse


def body_origin_state(
    com_pose: tuple[Vector, Quaternion],
    com_velocity: tuple[Vector, Vector],
    link_in_com: tuple[Vector, Quaternion],
) -> tuple[float, ...]:
    """The body link origin's state from PyBullet's readings of the base centre-of-mass frame.

    Args:
        com_pose: ``getBasePositionAndOrientation``: position [m], x-y-z-w orientation.
        com_velocity: ``getBaseVelocity``: linear velocity of the centre of mass [m/s] and
            angular velocity [rad/s], world frame.
        link_in_com: the body link frame in the centre-of-mass frame (position, x-y-z-w).

    Returns:
        13 floats in :class:`RobotState`'s order, world frame: origin position (3) [m],
        orientation w, x, y, z (4), origin velocity (3) [m/s], angular velocity (3) [rad/s].
        The origin is a point of the rigid base: v = v_com + omega x r, r = R_com p_link.
        ``compose`` and ``_quat_rotate`` written out in one function: this runs every tick.
    """
    (cx, cy, cz), (x, y, z, w) = com_pose
    (vx, vy, vz), (wx, wy, wz) = com_velocity
    (px, py, pz), (bx, by, bz, bw) = link_in_com
    tx, ty, tz = 2 * (y * pz - z * py), 2 * (z * px - x * pz), 2 * (x * py - y * px)
    rx = px + w * tx + y * tz - z * ty
    ry = py + w * ty + z * tx - x * tz
    rz = pz + w * tz + x * ty - y * tx
    return (
        cx + rx,
        cy + ry,
        cz + rz,
        w * bw - x * bx - y * by - z * bz,
        w * bx + x * bw + y * bz - z * by,
        w * by - x * bz + y * bw + z * bx,
        w * bz + x * by - y * bx + z * bw,
        vx + (wy * rz - wz * ry),
        vy + (wz * rx - wx * rz),
        vz + (wx * ry - wy * rx),
        wx,
        wy,
        wz,
    )


def joint_arrays(joint_states: tuple[tuple[Any, ...], ...]) -> np.ndarray:
    """(3, 4, 3) joint angles [rad], velocities [rad/s] and applied motor torques [N m] from a
    ``getJointStates`` reading of the 12 leg joints in gaitlab's order.

    One array, each (4, 3) block contiguous: ``q, qd, tau = joint_arrays(...)``.
    """
    # A reading is (position, velocity, reaction forces (6), applied motor torque) per joint.
    position, velocity, _, torque = zip(*joint_states, strict=True)
    return np.array((position, velocity, torque)).reshape(3, NUM_LEGS, JOINTS_PER_LEG)


@dataclass(frozen=True, eq=False)
class LegTables:
    """The leg geometry :func:`foot_velocities` reads, as the kernel takes it (C-contiguous
    float64; one per backend)."""

    origins: np.ndarray
    """(4, 3, 4, 4) joint origin transforms (:class:`~gaitlab.core.leg_chains.LegChains`)."""
    axes: np.ndarray
    """(4, 3, 3) unit joint axes."""
    foot_offset: np.ndarray
    """(4, 3) foot centre in the last joint's frame [m]."""
    foot_radius: np.ndarray
    """(4,) foot radius [m]."""

    @classmethod
    def of(cls, chains: LegChains, foot_radius: np.ndarray) -> LegTables:
        def table(values: np.ndarray) -> np.ndarray:
            return np.ascontiguousarray(values, dtype=float)

        return cls(
            table(chains.joint_origins),
            table(chains.joint_axes),
            table(chains.foot_offset),
            table(foot_radius),
        )


def foot_velocities(joints: np.ndarray, base: np.ndarray, legs: LegTables) -> np.ndarray:
    """(4, 3) world velocity of each foot's lowest point [m/s] (the contact point).

    From the measured motion: ``joints`` (3, 4, 3) of :func:`joint_arrays`, ``base`` (13,) of
    :func:`body_origin_state`, and the leg chains
    (:func:`~gaitlab.core.leg_velocity.foot_point_velocities`). The point belongs to the last link
    of the leg, so a rolling foot shows no slip even though its centre moves. PyBullet's own
    link velocities agree within the rounding of its single-precision link frames (1e-7 m/s,
    tests/test_pybullet_backend.py) but would cost a query every tick.
    """
    velocity = np.empty((NUM_LEGS, 3))
    foot_point_velocities(
        joints, base, legs.origins, legs.axes, legs.foot_offset, legs.foot_radius, velocity
    )
    return velocity


class PyBulletState(RobotState):
    """A :class:`RobotState` built from PyBullet's readings of one tick, whose joint arrays
    (``q``, ``joint_velocity``, ``joint_torque``: one conversion for the three),
    ``foot_contact`` and ``foot_velocity`` are converted when first read.

    Only the conversion is deferred, never a query: the raw readings are taken in the tick
    (immutable tuples), so a reader in any thread, at any later time, gets the value of that
    tick, equal to the eager one. The base pose and velocities and ``body_contact`` (which the
    runner reads every tick) are ordinary fields. ``dataclasses.replace`` gives a state with
    every value filled in; a pickled (or copied) state is a plain :class:`RobotState` with the
    values converted, so the raw tuples never cross a process boundary.

    Build with :meth:`from_readings`.
    """

    lazy_fields: ClassVar[frozenset[str]] = frozenset(
        {"q", "joint_velocity", "joint_torque", "foot_contact", "foot_velocity"}
    )
    """The fields converted when first read."""

    @classmethod
    def from_readings(
        cls,
        *,
        t: float,
        base: tuple[float, ...],
        foot_contact: list[bool],
        body_contact: bool,
        joint_states: tuple[tuple[Any, ...], ...],
        legs: LegTables,
    ) -> PyBulletState:
        """The state of one tick.

        Args:
            t: simulated time [s].
            base: :func:`body_origin_state`'s 13 floats.
            foot_contact: 4 flags, feet touching the ground (converted when read).
            body_contact: another link touches the ground.
            joint_states: ``getJointStates`` of the 12 leg joints (see :func:`joint_arrays`).
            legs: the leg geometry, for :func:`foot_velocities`.
        """
        # Not through the dataclass __init__: it would set the lazy fields, and costs as much
        # as the rest of the conversion (tests/test_pybullet_backend.py checks that every
        # other field of RobotState is given).
        base_array = np.array(base)
        return frozen_instance(
            cls,
            {
                "t": t,
                "base_position": base_array[0:3],
                "base_orientation": base_array[3:7],
                "base_linear_velocity": base_array[7:10],
                "base_angular_velocity": base_array[10:13],
                "orientation_valid": True,
                "_foot_contact": foot_contact,
                "body_contact": body_contact,
                "battery_voltage": None,
                "faults": (),
                "_joint_states": joint_states,
                "_base": base_array,
                "_legs": legs,
            },
        )

    @functools.cached_property
    def _joints(self) -> np.ndarray:
        return joint_arrays(self.__dict__["_joint_states"])

    @functools.cached_property
    def q(self) -> np.ndarray:  # type: ignore[override]
        """(4, 3) measured joint angles [rad]."""
        return self._joints[0]

    @functools.cached_property
    def joint_velocity(self) -> np.ndarray | None:  # type: ignore[override]
        """(4, 3) measured joint velocities [rad/s]."""
        return self._joints[1]

    @functools.cached_property
    def joint_torque(self) -> np.ndarray | None:  # type: ignore[override]
        """(4, 3) joint torques the motors applied [N m]."""
        return self._joints[2]

    @functools.cached_property
    def foot_contact(self) -> np.ndarray:  # type: ignore[override]
        """(4,) True where the foot touches the ground."""
        return np.array(self.__dict__["_foot_contact"], dtype=bool)

    @functools.cached_property
    def foot_velocity(self) -> np.ndarray | None:  # type: ignore[override]
        """(4, 3) velocity of each foot's lowest point in the world frame [m/s]."""
        return foot_velocities(self._joints, self.__dict__["_base"], self.__dict__["_legs"])

    def __reduce__(self) -> tuple[type[RobotState], tuple[Any, ...]]:
        # Pickle and copy as the plain state, values converted.
        return RobotState, tuple(getattr(self, f.name) for f in dataclasses.fields(RobotState))
