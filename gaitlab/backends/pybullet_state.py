"""PyBullet's readings of one control tick -> :class:`~gaitlab.backends.base.RobotState`.

The conversion of :class:`~gaitlab.backends.pybullet_backend.PyBulletBackend`, apart from the
scene: pose arithmetic on PyBullet's x, y, z, w quaternions (PyBullet's own
``multiplyTransforms`` works in single precision), the body link origin from the centre-of-mass
frame PyBullet reports, and :class:`PyBulletState`, which converts what most ticks never read
only when it is first read. Foot velocities are derived from the joint and base readings (the
leg chains' kinematics, :func:`foot_velocities`) instead of a fifth query per tick, and the base
velocity from two consecutive base poses (:func:`com_velocity_from_poses`) instead of a fourth.
Imports neither PyBullet nor anything else heavy.

Why lazy: at 300 Hz the simulation's real-time loop publishes every state, yet the web page
looks at one in ten and only the gait-quality metrics read joint rates, torques, contacts and
foot velocities. Converting PyBullet's tuples to arrays cost more per tick than querying them.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from gaitlab.backends.base import MeasuredRows, RobotState, rotation_matrix
from gaitlab.core.leg_chains import LegChains
from gaitlab.core.leg_velocity import foot_point_velocities
from gaitlab.core.legs import JOINTS_PER_LEG, NUM_LEGS
from gaitlab.frozen import frozen_instance, lazy_attribute

__all__ = [
    "LegTables",
    "PyBulletState",
    "Quaternion",
    "Vector",
    "MAX_DERIVED_TURN",
    "body_origin_pose",
    "body_origin_state",
    "com_velocity_from_poses",
    "compose",
    "foot_velocities",
    "invert",
    "JointReadings",
    "joint_arrays",
    "points_to_world",
    "turned_less_than",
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


def body_origin_pose(
    com_pose: tuple[Vector, Quaternion], link_in_com: tuple[Vector, Quaternion]
) -> tuple[float, ...]:
    """The body link origin's pose from PyBullet's pose of the base centre-of-mass frame.

    Args:
        com_pose: ``getBasePositionAndOrientation``: position [m], x-y-z-w orientation.
        link_in_com: the body link frame in the centre-of-mass frame (position, x-y-z-w).

    Returns:
        7 floats, world frame: origin position (3) [m], orientation w, x, y, z (4)
        (:attr:`RobotState.base_pose_floats`). ``compose`` and ``_quat_rotate`` written out in
        one function: this runs every tick.
    """
    (cx, cy, cz), (x, y, z, w) = com_pose
    (px, py, pz), (bx, by, bz, bw) = link_in_com
    tx, ty, tz = 2 * (y * pz - z * py), 2 * (z * px - x * pz), 2 * (x * py - y * px)
    return (
        cx + (px + w * tx + y * tz - z * ty),
        cy + (py + w * ty + z * tx - x * tz),
        cz + (pz + w * tz + x * ty - y * tx),
        w * bw - x * bx - y * by - z * bz,
        w * bx + x * bw + y * bz - z * by,
        w * by - x * bz + y * bw + z * bx,
        w * bz + x * by - y * bx + z * bw,
    )


def points_to_world(
    points: np.ndarray, position: Sequence[float], wxyz: Sequence[float]
) -> np.ndarray:
    """Points (..., 3) of the body frame in the world frame [m], for the body at ``position``
    [m] with orientation ``wxyz`` (w, x, y, z)."""
    return np.asarray(position, dtype=float) + points @ rotation_matrix(wxyz).T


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
        orientation w, x, y, z (4) (:func:`body_origin_pose`), origin velocity (3) [m/s],
        angular velocity (3) [rad/s]. The origin is a point of the rigid base:
        v = v_com + omega x r, r = R_com p_link.
    """
    (vx, vy, vz), (wx, wy, wz) = com_velocity
    rx, ry, rz = _quat_rotate(com_pose[1], link_in_com[0])
    return (
        *body_origin_pose(com_pose, link_in_com),
        vx + (wy * rz - wz * ry),
        vy + (wz * rx - wx * rz),
        vz + (wx * ry - wy * rx),
        wx,
        wy,
        wz,
    )


MAX_DERIVED_TURN = 0.5
"""Largest rotation of the base in one physics step [rad] (150 rad/s at 300 Hz) for which its
velocity is derived from its poses (:func:`com_velocity_from_poses`); beyond it the backend asks
PyBullet. Bullet caps the rotation it integrates in a step at pi/4 (``ANGULAR_MOTION_THRESHOLD``),
and a capped step no longer tells the angular velocity."""
_COS_HALF_MAX_TURN = math.cos(0.5 * MAX_DERIVED_TURN)


def turned_less_than(before: Quaternion, after: Quaternion) -> bool:
    """True if the rotation from x-y-z-w orientation ``before`` to ``after`` is smaller than
    :data:`MAX_DERIVED_TURN` (|q0 . q1| is the cosine of half the angle between unit
    quaternions: a test cheap enough for every tick)."""
    ax, ay, az, aw = before
    bx, by, bz, bw = after
    return abs(ax * bx + ay * by + az * bz + aw * bw) > _COS_HALF_MAX_TURN


def com_velocity_from_poses(
    before: tuple[Vector, Quaternion], after: tuple[Vector, Quaternion], timestep: float
) -> tuple[Vector, Vector]:
    """The base centre of mass's velocity at the end of one physics step, as
    ``getBaseVelocity`` reports it (linear [m/s], angular [rad/s], world frame), from its poses
    (``getBasePositionAndOrientation``) before and after the step of ``timestep`` [s].

    Bullet integrates a multibody's base with semi-implicit Euler
    (``btMultiBody::stepPositionsMultiDof``): the step moves the centre of mass by ``timestep``
    times the new velocity, and turns the base by the exponential map of ``timestep`` times the
    new angular velocity. Inverted: v = (p1 - p0) / h, and omega = axis * angle / h of the
    world-frame rotation q1 q0^-1. Equal to the query to rounding (1e-14;
    tests/test_pybullet_velocity.py) for a step that turned less than :data:`MAX_DERIVED_TURN`.
    """
    (x0, y0, z0), (qx, qy, qz, qw) = before
    (x1, y1, z1), orientation = after
    x, y, z, w = _quat_multiply(orientation, (-qx, -qy, -qz, qw))
    if w < 0.0:  # the same rotation, the short way round
        x, y, z, w = -x, -y, -z, -w
    sine = math.sqrt(x * x + y * y + z * z)  # sin(angle / 2)
    scale = 2.0 * math.atan2(sine, w) / (sine * timestep) if sine > 0.0 else 0.0
    return (
        ((x1 - x0) / timestep, (y1 - y0) / timestep, (z1 - z0) / timestep),
        (x * scale, y * scale, z * scale),
    )


JointReadings = tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]
"""Angles [rad], rates [rad/s] and applied motor torques [N m] of the 12 leg joints in
gaitlab's order: three tuples of 12 floats, as the backend keeps them of a ``getJointStates``
reading."""


def joint_arrays(joints: JointReadings) -> np.ndarray:
    """(3, 4, 3) joint angles [rad], velocities [rad/s] and applied motor torques [N m] from
    :data:`JointReadings`.

    One array, each (4, 3) block contiguous: ``q, qd, tau = joint_arrays(...)``.
    """
    return np.array(joints).reshape(3, NUM_LEGS, JOINTS_PER_LEG)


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
    """(n, 4, 3) world velocity of each foot's lowest point [m/s] (the contact point) in ``n``
    measured states.

    From the measured motion: ``joints`` (n, 3, 4, 3), each a :func:`joint_arrays`, ``base``
    (n, 13), each a :func:`body_origin_state`, and the leg chains
    (:func:`~gaitlab.core.leg_velocity.foot_point_velocities`). The point belongs to the last link
    of the leg, so a rolling foot shows no slip even though its centre moves. PyBullet's own
    link velocities agree within the rounding of its single-precision link frames (1e-7 m/s,
    tests/test_pybullet_backend.py) but would cost a query every tick.
    """
    velocity = np.empty((len(base), NUM_LEGS, 3))
    foot_point_velocities(
        joints, base, legs.origins, legs.axes, legs.foot_offset, legs.foot_radius, velocity
    )
    return velocity


class PyBulletState(RobotState):
    """A :class:`RobotState` built from PyBullet's readings of one tick, whose arrays are
    converted when first read: the joint arrays (``q``, ``joint_velocity``, ``joint_torque``:
    one conversion for the three), the base arrays (``base_position``, ``base_orientation``,
    ``base_linear_velocity``, ``base_angular_velocity``: one for the four), ``foot_contact`` and
    ``foot_velocity``.

    Only the conversion is deferred, never a query: the raw readings are taken in the tick
    (immutable tuples), so a reader in any thread, at any later time, gets the value of that
    tick, equal to the eager one. What the runner reads every tick is stored as it is built:
    ``body_contact`` and the base pose as floats (:attr:`RobotState.base_pose_floats`). The
    fields a simulation always reports the same way (``orientation_valid``, no
    ``battery_voltage``, no ``faults``) are the class's. ``dataclasses.replace`` gives a state
    with every value filled in; a pickled (or copied) state is a plain :class:`RobotState` with
    the values converted, so the raw tuples never cross a process boundary.

    Build with :meth:`from_readings`.
    """

    lazy_fields: ClassVar[frozenset[str]] = frozenset(
        {
            "q",
            "joint_velocity",
            "joint_torque",
            "base_position",
            "base_orientation",
            "base_linear_velocity",
            "base_angular_velocity",
            "foot_contact",
            "foot_velocity",
        }
    )
    """The fields converted when first read."""
    constant_fields: ClassVar[frozenset[str]] = frozenset(
        {"orientation_valid", "battery_voltage", "faults"}
    )
    """The fields every simulated state has the same value of (:class:`RobotState`'s
    defaults: orientation measured, no battery, no faults), read from the class."""

    @classmethod
    def from_readings(
        cls,
        *,
        t: float,
        com_pose: tuple[Vector, Quaternion],
        com_velocity: tuple[Vector, Vector] | None,
        link_in_com: tuple[Vector, Quaternion],
        com_pose_before: tuple[Vector, Quaternion] | None = None,
        timestep: float = 0.0,
        foot_contact: list[bool],
        body_contact: bool,
        joints: JointReadings,
        legs: LegTables,
    ) -> PyBulletState:
        """The state of one tick.

        Args:
            t: simulated time [s].
            com_pose, com_velocity, link_in_com: as :func:`body_origin_state` takes them;
                ``com_velocity`` None: derived from ``com_pose_before``, the pose one physics
                step of ``timestep`` [s] earlier (:func:`com_velocity_from_poses`), when read.
            foot_contact: 4 flags, feet touching the ground (converted when read).
            body_contact: another link touches the ground.
            joints: the 12 leg joints (:data:`JointReadings`), converted when read.
            legs: the leg geometry, for :func:`foot_velocities`.
        """
        # Not through the dataclass __init__: it would set the lazy fields, and costs as much
        # as the rest of the conversion (tests/test_pybullet_backend.py checks that every
        # other field of RobotState is given).
        return frozen_instance(
            cls,
            {
                "t": t,
                "base_pose_floats": body_origin_pose(com_pose, link_in_com),
                "_foot_contact": foot_contact,
                "body_contact": body_contact,
                "_joints_read": joints,
                "_base_readings": (com_pose, com_velocity, link_in_com, com_pose_before, timestep),
                "_legs": legs,
            },
        )

    @lazy_attribute
    def _joints(self) -> np.ndarray:
        return joint_arrays(self.__dict__["_joints_read"])

    @lazy_attribute
    def _base(self) -> np.ndarray:
        """(13,) :func:`body_origin_state`."""
        com_pose, com_velocity, link_in_com, before, timestep = self.__dict__["_base_readings"]
        if com_velocity is None:
            com_velocity = com_velocity_from_poses(before, com_pose, timestep)
        return np.array(body_origin_state(com_pose, com_velocity, link_in_com))

    @lazy_attribute
    def q(self) -> np.ndarray:  # type: ignore[override]
        """(4, 3) measured joint angles [rad]."""
        return self._joints[0]

    @lazy_attribute
    def joint_velocity(self) -> np.ndarray | None:  # type: ignore[override]
        """(4, 3) measured joint velocities [rad/s]."""
        return self._joints[1]

    @lazy_attribute
    def joint_torque(self) -> np.ndarray | None:  # type: ignore[override]
        """(4, 3) joint torques the motors applied [N m]."""
        return self._joints[2]

    @lazy_attribute
    def base_position(self) -> np.ndarray:  # type: ignore[override]
        """(3,) base (body link) origin in the world frame [m]."""
        return self._base[0:3]

    @lazy_attribute
    def base_orientation(self) -> np.ndarray:  # type: ignore[override]
        """(4,) base orientation, quaternion w, x, y, z (world from body)."""
        return self._base[3:7]

    @lazy_attribute
    def base_linear_velocity(self) -> np.ndarray:  # type: ignore[override]
        """(3,) base velocity in the world frame [m/s]."""
        return self._base[7:10]

    @lazy_attribute
    def base_angular_velocity(self) -> np.ndarray:  # type: ignore[override]
        """(3,) base angular velocity in the world frame [rad/s]."""
        return self._base[10:13]

    @lazy_attribute
    def foot_contact(self) -> np.ndarray:  # type: ignore[override]
        """(4,) True where the foot touches the ground."""
        return np.array(self.__dict__["_foot_contact"], dtype=bool)

    @lazy_attribute
    def foot_velocity(self) -> np.ndarray | None:  # type: ignore[override]
        """(4, 3) velocity of each foot's lowest point in the world frame [m/s]."""
        return foot_velocities(self._joints[None], self._base[None], self.__dict__["_legs"])[0]

    @classmethod
    def stack_measurements(cls, states: Sequence[RobotState]) -> MeasuredRows:
        """The measurements of many states in one pass: the joint readings of all of them in
        one array, the foot velocities in one kernel call (equal, bit for bit, to each state's
        own). States not built from readings, or of two robots, are converted one by one."""
        legs = states[0].__dict__.get("_legs") if states else None
        if legs is None or any(
            type(state) is not cls or state.__dict__.get("_legs") is not legs for state in states
        ):
            return super().stack_measurements(states)
        n = len(states)
        joints = np.array([state.__dict__["_joints_read"] for state in states])
        joints = joints.reshape(n, 3, NUM_LEGS, JOINTS_PER_LEG)
        base = np.array([state._base for state in states])  # type: ignore[attr-defined]
        return MeasuredRows(
            foot_contact=np.array([state.__dict__["_foot_contact"] for state in states], bool),
            foot_velocity=foot_velocities(joints, base, legs),
            joint_power=(joints[:, 2] * joints[:, 1]).reshape(n, NUM_LEGS * JOINTS_PER_LEG),
        )

    def __reduce__(self) -> tuple[type[RobotState], tuple[Any, ...]]:
        # Pickle and copy as the plain state, values converted.
        return RobotState, tuple(getattr(self, f.name) for f in dataclasses.fields(RobotState))
