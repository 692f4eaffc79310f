"""The robot model: a quadruped's four 3-DoF legs read from a URDF.

:meth:`RobotModel.from_urdf` finds the legs in the link tree, classifies them front/hind and
left/right and maps them onto the paper's leg order (RF, LF, RH, LH). That mapping lives in
:func:`leg_index_for_corner`, and nowhere else in gaitlab. The URDF's own names (FR, RL, fr,
hl, ...) are kept in :attr:`RobotModel.urdf_leg_names` and :attr:`RobotModel.joint_names` for
display.

Reading the file: :mod:`gaitlab.robot.urdf_file`; finding the legs in it:
:mod:`gaitlab.robot.urdf_legs`.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from gaitlab.core.kinematics import (
    LegChains,
    LegIKSolver,
    forward_kinematics,
    joint_positions,
    make_leg_ik,
)
from gaitlab.core.legs import IS_FRONT, IS_LEFT, JOINTS_PER_LEG, LEG_NAMES, NUM_LEGS
from gaitlab.errors import RobotModelError
from gaitlab.robot.urdf_file import load_urdf
from gaitlab.robot.urdf_legs import leg_index_for_corner, leniency_notes, read_legs

__all__ = ["RobotModel", "leg_index_for_corner"]

_log = logging.getLogger(__name__)

_NOMINAL_REACH_FRACTIONS = (0.75, 0.7, 0.8, 0.65, 0.85, 0.6, 0.9, 0.55, 0.5)


def _frozen(array: np.ndarray) -> np.ndarray:
    array = np.array(array, dtype=float)
    array.setflags(write=False)
    return array


@dataclass(frozen=True, eq=False, repr=False)
class RobotModel:
    """Geometry, limits and kinematics of a quadruped with four 3-DoF legs.

    Arrays have the legs on the first axis in :data:`~gaitlab.core.legs.LEG_NAMES` order and
    are read-only. Build it with :meth:`from_urdf` (or :func:`gaitlab.robot.catalog.load_robot`).
    """

    name: str
    """Display name of the robot."""

    chains: LegChains
    """Leg geometry and joint limits, body frame = frame of :attr:`body_link`."""

    joint_names: tuple[tuple[str, str, str], ...]
    """(4, 3) URDF names of the abduction, hip and knee joints of each leg."""

    actuated_joint_names: tuple[str, ...]
    """All actuated joints in the URDF's order (as ``yourdfpy.URDF.actuated_joint_names``)."""

    foot_links: tuple[str, ...]
    """(4,) URDF link that carries each foot."""

    foot_radius: np.ndarray
    """Shape (4,): radius of each foot's collision sphere [m]; 0 without a sphere."""

    effort_limits: np.ndarray
    """Shape (4, 3): joint effort limits [N m]; inf when the URDF gives none."""

    velocity_limits: np.ndarray
    """Shape (4, 3): joint velocity limits [rad/s]; inf when the URDF gives none."""

    body_link: str
    """Root link of the URDF; its frame is the body frame (x forward, y left, z up)."""

    urdf_leg_names: tuple[str, ...] = LEG_NAMES
    """(4,) the URDF's own name of each leg (e.g. "FR", "RL", "fr"), for display."""

    urdf_path: Path | None = None
    """The URDF file the model was read from."""

    mass: float | None = None
    """Total mass of the URDF's links [kg] (None when no link has an inertial mass)."""

    ik: LegIKSolver = field(init=False, repr=False)
    """Leg IK solver: closed form for the standard layout, numeric otherwise."""

    def __post_init__(self) -> None:
        if not isinstance(self.chains, LegChains):
            raise RobotModelError("RobotModel.chains must be a LegChains")
        for name, shape in (
            ("foot_radius", (NUM_LEGS,)),
            ("effort_limits", (NUM_LEGS, JOINTS_PER_LEG)),
            ("velocity_limits", (NUM_LEGS, JOINTS_PER_LEG)),
        ):
            array = _frozen(getattr(self, name))
            if array.shape != shape:
                raise RobotModelError(f"RobotModel.{name} must have shape {shape}")
            object.__setattr__(self, name, array)
        if (self.foot_radius < 0).any() or not np.isfinite(self.foot_radius).all():
            raise RobotModelError("foot radii must be finite and >= 0")
        names = tuple(tuple(str(n) for n in leg) for leg in self.joint_names)
        if len(names) != NUM_LEGS or any(len(leg) != JOINTS_PER_LEG for leg in names):
            raise RobotModelError("RobotModel.joint_names must be 4 legs x 3 joint names")
        object.__setattr__(self, "joint_names", names)
        object.__setattr__(self, "actuated_joint_names", tuple(self.actuated_joint_names))
        for name in ("foot_links", "urdf_leg_names"):
            value = tuple(str(v) for v in getattr(self, name))
            if len(value) != NUM_LEGS:
                raise RobotModelError(f"RobotModel.{name} must name 4 legs, got {len(value)}")
            object.__setattr__(self, name, value)
        missing = [n for leg in names for n in leg if n not in self.actuated_joint_names]
        if missing:
            raise RobotModelError(f"leg joints {missing} are not in actuated_joint_names")
        index = {n: i for i, n in enumerate(self.actuated_joint_names)}
        urdf_index = np.array([[index[n] for n in leg] for leg in names], dtype=np.intp)
        urdf_index.setflags(write=False)
        object.__setattr__(self, "_urdf_index", urdf_index)
        object.__setattr__(self, "ik", make_leg_ik(self.chains, stance=self._standing_poses()))

    def __repr__(self) -> str:
        return (
            f"RobotModel(name={self.name!r}, legs={self.urdf_leg_names}, "
            f"ik={type(self.ik).__name__}, urdf_path={str(self.urdf_path)!r})"
        )

    # ------------------------------------------------------------------ loading

    @classmethod
    def from_urdf(cls, path: str | os.PathLike[str], *, name: str | None = None) -> RobotModel:
        """Read a quadruped from a URDF file (meshes are not loaded).

        Args:
            path: the URDF file.
            name: display name; defaults to the URDF's robot name.

        Raises:
            RobotModelError: the file is missing or unparsable, or does not describe four legs of
                three revolute joints (the message says what was found).
        """
        path = Path(path)
        urdf, xml_problem = load_urdf(path)
        try:
            fields = read_legs(path, urdf)
            if name:
                fields["name"] = name
            model = cls(urdf_path=path, **fields)
        except RobotModelError as exc:
            if xml_problem is None:
                raise
            raise RobotModelError(
                f"{exc} (the file is not well-formed XML: {xml_problem})"
            ) from exc
        lenient = leniency_notes(urdf, xml_problem)
        if lenient:
            _log.warning("%s: %s", path, "; ".join(lenient))
        return model

    # --------------------------------------------------------------- geometry

    @property
    def joint_lower(self) -> np.ndarray:
        """Shape (4, 3): lower joint limits [rad] (-inf for continuous joints)."""
        return self.chains.lower

    @property
    def joint_upper(self) -> np.ndarray:
        """Shape (4, 3): upper joint limits [rad] (+inf for continuous joints)."""
        return self.chains.upper

    @property
    def hip_positions(self) -> np.ndarray:
        """Shape (4, 3): position of each leg's first (abduction) joint, body frame [m]."""
        return self.chains.hip_positions

    @cached_property
    def _straight_leg(self) -> np.ndarray:
        """Shape (4, 4, 3): joint origins and foot at q = 0, body frame [m]."""
        return joint_positions(self.chains, np.zeros((NUM_LEGS, JOINTS_PER_LEG)))

    @cached_property
    def leg_plane_offset(self) -> np.ndarray:
        """Shape (4,): lateral (body y) offset of the foot from the hip at zero abduction [m].

        Negative for right legs on usual robots (the foot plane lies outside the hip).
        """
        return _frozen(self._straight_leg[:, 3, 1] - self.hip_positions[:, 1])

    @cached_property
    def max_leg_reach(self) -> np.ndarray:
        """Shape (4,): largest distance from the hip pitch joint (joint 1) to the foot [m].

        Thigh plus shank length in the leg plane for the standard layout; the sum of the link
        vectors' lengths otherwise.
        """
        t2 = self.chains.joint_origins[:, 2, :3, 3]
        f = self.chains.foot_offset
        if self.chains.is_standard_layout:
            reach = np.hypot(t2[:, 0], t2[:, 2]) + np.hypot(f[:, 0], f[:, 2])
        else:
            reach = np.linalg.norm(t2, axis=-1) + np.linalg.norm(f, axis=-1)
        return _frozen(reach)

    def neutral_feet(self, body_height: float) -> np.ndarray:
        """P_idle of the paper: each foot straight below its hip, on flat ground.

        x is the hip pitch joint's x, y the foot's lateral position with zero abduction (the leg
        plane), and ``z = -body_height + foot_radius`` so that ``body_height`` is the height of the
        body origin above the ground when the foot spheres touch it.

        Args:
            body_height: height of the body origin above the ground [m].

        Returns:
            Foot positions, shape (4, 3) [m], body frame.
        """
        feet = np.empty((NUM_LEGS, 3))
        feet[:, 0] = self._straight_leg[:, 1, 0]
        feet[:, 1] = self._straight_leg[:, 3, 1]
        feet[:, 2] = self.foot_radius - float(body_height)
        return feet

    @cached_property
    def hip_length_h(self) -> float:
        """h of the paper's turning equation (14): front-to-hind hip distance along x [m]."""
        x = self.hip_positions[:, 0]
        return float(x[IS_FRONT].mean() - x[~IS_FRONT].mean())

    @cached_property
    def foot_width_b(self) -> float:
        """b of the paper's turning equation (14): left-to-right neutral foot distance [m]."""
        y = self._straight_leg[:, 3, 1]
        return float(y[IS_LEFT].mean() - y[~IS_LEFT].mean())

    @cached_property
    def _candidate_heights(self) -> tuple[float, ...]:
        """Standing heights [m] with the feet below the hips at 75 %, 70 %, 80 %, ... of the
        reach (:data:`_NOMINAL_REACH_FRACTIONS`), in order of preference."""
        hip_pitch_z = self._straight_leg[:, 1, 2]
        return tuple(
            float(np.min(self.foot_radius - hip_pitch_z + fraction * self.max_leg_reach))
            for fraction in _NOMINAL_REACH_FRACTIONS
        )

    def _standing_poses(self) -> np.ndarray:
        """(K, 4, 3): the neutral stance at each candidate height, where the IK chooses each
        leg's knee branch (the first pose a leg can stand at within its limits decides)."""
        return np.stack([self.neutral_feet(height) for height in self._candidate_heights])

    @cached_property
    def nominal_body_height(self) -> float:
        """A sensible standing height [m]: feet straight below the hips at ~75 % of the reach.

        If that stance violates the joint limits, other fractions of the reach (0.5 to 0.9) are
        tried; the first that works is used.
        """
        for height in self._candidate_heights:
            if not self._stance_failures(height):
                return height
        return self._candidate_heights[0]

    @property
    def knee_bends(self) -> np.ndarray:
        """Shape (4,): each leg's knee bend, -1 backward (knee behind the hip-foot line) or +1
        forward, chosen once from the joint limits at the standing pose (mirrored legs alike)
        and used by every IK solution (:mod:`gaitlab.core.kinematics`)."""
        return self.ik.knee_bends

    def _stance_failures(self, body_height: float) -> list[str]:
        result = self.ik.solve(self.neutral_feet(body_height))
        return result.describe_failures(self.joint_names)

    def check_body_height(self, body_height: float) -> None:
        """Check that the neutral stance at this height is reachable within the joint limits.

        Args:
            body_height: height of the body origin above the ground [m].

        Raises:
            RobotModelError: the height is not a positive number, or a leg cannot reach its
                neutral foot position or would leave its joint limits (each problem is named).
        """
        try:
            height = float(body_height)
        except (TypeError, ValueError) as exc:
            raise RobotModelError(
                f"{self._where}: body height must be a number, got {body_height!r}"
            ) from exc
        if not (math.isfinite(height) and height > 0):
            raise RobotModelError(
                f"{self._where}: body height must be a positive length in m, got {height}"
            )
        failures = self._stance_failures(height)
        if failures:
            raise RobotModelError(
                f"{self._where}: neutral stance at body height {height:.3f} m is not feasible: "
                + "; ".join(failures)
            )

    @property
    def _where(self) -> str:
        """The robot in messages: its name and URDF file."""
        return self.name if self.urdf_path is None else f"{self.name} ({self.urdf_path})"

    # ------------------------------------------------------------- kinematics

    def forward_kinematics(self, q: np.ndarray) -> np.ndarray:
        """Foot positions (..., 4, 3) [m], body frame, for joint angles q (..., 4, 3) [rad]."""
        return forward_kinematics(self.chains, q)

    def joint_positions(self, q: np.ndarray) -> np.ndarray:
        """Joint origins and feet (..., 4, 4, 3) [m], body frame, for q (..., 4, 3) [rad]."""
        return joint_positions(self.chains, q)

    def q_to_urdf(self, q: np.ndarray) -> np.ndarray:
        """Reorder joint angles (..., 4, 3) [rad] into the URDF's actuated order.

        Returns:
            Shape (..., n_actuated) [rad]; actuated joints outside the legs (if any) are 0.
        """
        q = np.asarray(q, dtype=float)
        if q.shape[-2:] != (NUM_LEGS, JOINTS_PER_LEG):
            raise RobotModelError(f"q must have shape (..., 4, 3), got {q.shape}")
        out = np.zeros(q.shape[:-2] + (len(self.actuated_joint_names),))
        out[..., self._urdf_index] = q
        return out

    def q_from_urdf(self, values: np.ndarray) -> np.ndarray:
        """Joint angles (..., n_actuated) in the URDF's actuated order -> (..., 4, 3) [rad]."""
        values = np.asarray(values, dtype=float)
        if values.shape[-1:] != (len(self.actuated_joint_names),):
            raise RobotModelError(
                f"expected (..., {len(self.actuated_joint_names)}) joint values, "
                f"got shape {values.shape}"
            )
        return values[..., self._urdf_index]
