"""The robot model: a quadruped's four 3-DoF legs read from a URDF.

:meth:`RobotModel.from_urdf` finds the legs in the link tree, classifies them front/hind and
left/right and maps them onto the paper's leg order (RF, LF, RH, LH). That mapping lives in
:func:`leg_index_for_corner`, and nowhere else in gaitlab. The URDF's own names (FR, RL, fr,
hl, ...) are kept in :attr:`RobotModel.urdf_leg_names` and :attr:`RobotModel.joint_names` for
display.

Leg detection rules:

- The body is the root link (the only link that is no joint's child); the body frame is its frame.
- A *chain* is the sequence of non-fixed joints from the root to a leaf link; chains that are
  the start of a longer chain (side branches such as A1's ``FR_upper_shoulder``) are dropped.
  A leg is a chain of exactly three revolute or continuous joints; there must be four.
- The foot is found among the links reached from the third joint's child through fixed joints
  only: the collision sphere farthest from the knee if there is one (foot point = sphere centre,
  foot radius = its radius), else the deepest such link farthest from the knee (its origin,
  radius 0).

Reading the file: lenient where the ecosystem is, strict where it matters. A joint whose lower
limit lies above its upper limit is loaded as unlimited, as PyBullet does, and a file that is
not well-formed XML but that yourdfpy recovers is read as recovered; each load that needed such
leniency logs one warning (logger ``gaitlab.robot.model``; on a program without logging set up,
one line on stderr) naming the file and the joints. The file is the user's to fix, not the
calling program's, hence logging rather than :mod:`warnings`. yourdfpy's own log lines are
captured, never printed; every :class:`~gaitlab.errors.RobotModelError` about a file names the
file and, where there is one, the URDF joint or link.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import re
import threading
import xml.etree.ElementTree as ET
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
import yourdfpy

from gaitlab.core.kinematics import (
    LegChains,
    LegIKSolver,
    forward_kinematics,
    joint_positions,
    make_leg_ik,
)
from gaitlab.core.legs import IS_FRONT, IS_LEFT, JOINTS_PER_LEG, LEG_NAMES, NUM_LEGS
from gaitlab.errors import KinematicsError, RobotModelError

__all__ = ["RobotModel", "leg_index_for_corner"]

_log = logging.getLogger(__name__)

_LEG_JOINT_TYPES = ("revolute", "continuous")
_MIN_LINK_LENGTH = 1e-6  # [m]
_NOMINAL_REACH_FRACTIONS = (0.75, 0.7, 0.8, 0.65, 0.85, 0.6, 0.9, 0.55, 0.5)


def leg_index_for_corner(front: bool, left: bool) -> int:
    """Index in :data:`~gaitlab.core.legs.LEG_NAMES` of the leg at a body corner.

    The one place where a leg's position on the body is turned into the paper's leg order.
    """
    (index,) = np.flatnonzero((front == IS_FRONT) & (left == IS_LEFT))
    return int(index)


def _frozen(array: np.ndarray) -> np.ndarray:
    array = np.array(array, dtype=float)
    array.setflags(write=False)
    return array


@dataclass(frozen=True)
class _FoundLeg:
    """A leg as found in the URDF, before it is put in paper order."""

    joints: tuple[yourdfpy.Joint, yourdfpy.Joint, yourdfpy.Joint]
    origins: np.ndarray  # (3, 4, 4)
    foot_link: str
    foot_offset: np.ndarray  # (3,)
    foot_radius: float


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
        urdf, xml_problem = _load_urdf(path)
        try:
            model = cls._from_parsed(path, urdf, name)
        except RobotModelError as exc:
            if xml_problem is None:
                raise
            raise RobotModelError(
                f"{exc} (the file is not well-formed XML: {xml_problem})"
            ) from exc
        lenient = []
        if xml_problem is not None:
            lenient.append(f"not well-formed XML ({xml_problem}), read as yourdfpy recovers it")
        reversed_limits = [
            f"'{j.name}' ({j.limit.lower:g} > {j.limit.upper:g})"
            for j in urdf.robot.joints
            if _has_reversed_limits(j)
        ]
        if reversed_limits:
            lenient.append(
                f"joint(s) {', '.join(reversed_limits)} have the lower limit above the upper "
                "limit; loaded as unlimited, as PyBullet does"
            )
        if lenient:
            _log.warning("%s: %s", path, "; ".join(lenient))
        return model

    @classmethod
    def _from_parsed(cls, path: Path, urdf: yourdfpy.URDF, name: str | None) -> RobotModel:
        robot = urdf.robot
        links = {link.name: link for link in robot.links}
        for joint in robot.joints:
            for role, link in (("parent", joint.parent), ("child", joint.child)):
                if link not in links:
                    raise RobotModelError(
                        f"{path}: joint '{joint.name}' has unknown {role} link '{link}'"
                    )
        children = {joint.child for joint in robot.joints}
        roots = [link.name for link in robot.links if link.name not in children]
        if len(roots) != 1:
            raise RobotModelError(
                f"{path}: expected one root link, found {len(roots)}: {roots or 'none (a cycle)'}"
            )
        root = roots[0]
        below_root = [joint for joint in robot.joints if joint.parent == root]
        if len(below_root) == 1 and below_root[0].type == "floating":
            root = below_root[0].child  # a "world" link floating above the body
        found = _find_legs(path, root, robot.joints, links)
        corners = _classify_legs(path, found)
        order = [corners[leg] for leg in range(NUM_LEGS)]
        legs = [found[i] for i in order]

        for leg in legs:
            _check_link_lengths(path, leg)
            _check_numbers(path, leg)
        lower = np.array([[_limit(j, "lower") for j in leg.joints] for leg in legs])
        upper = np.array([[_limit(j, "upper") for j in leg.joints] for leg in legs])
        try:
            chains = LegChains(
                joint_origins=np.stack([leg.origins for leg in legs]),
                joint_axes=np.array([[_axis(path, j) for j in leg.joints] for leg in legs]),
                foot_offset=np.stack([leg.foot_offset for leg in legs]),
                lower=lower,
                upper=upper,
            )
        except KinematicsError as exc:  # _check_numbers should have named the joint already
            joints = ", ".join(j.name for leg in legs for j in leg.joints)
            raise RobotModelError(f"{path}: legs [{joints}]: {exc}") from exc
        joint_names = tuple(tuple(j.name for j in leg.joints) for leg in legs)
        return cls(
            name=name or robot.name or path.stem,
            chains=chains,
            joint_names=joint_names,
            actuated_joint_names=tuple(urdf.actuated_joint_names),
            foot_links=tuple(leg.foot_link for leg in legs),
            foot_radius=np.array([leg.foot_radius for leg in legs]),
            effort_limits=np.array([[_limit(j, "effort") for j in leg.joints] for leg in legs]),
            velocity_limits=np.array([[_limit(j, "velocity") for j in leg.joints] for leg in legs]),
            body_link=root,
            urdf_leg_names=_urdf_leg_names(legs),
            urdf_path=path,
            mass=_total_mass(urdf),
        )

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


# ---------------------------------------------------------------------- URDF parsing helpers


_YOURDFPY_LOGGERS = ("yourdfpy", "yourdfpy.urdf")
_RECOVERED = "Using different parsing approach."  # yourdfpy's line when lxml gave up


class _ThreadRecords(logging.Filter):
    """Keeps the records logged by one thread (and drops them from the log); others pass."""

    def __init__(self) -> None:
        super().__init__()
        self.thread = threading.get_ident()
        self.records: list[logging.LogRecord] = []

    def filter(self, record: logging.LogRecord) -> bool:
        if record.thread != self.thread:
            return True
        self.records.append(record)
        return False


@contextlib.contextmanager
def _yourdfpy_log_captured() -> Iterator[list[logging.LogRecord]]:
    """Capture what yourdfpy logs from this thread (it would reach stderr through logging's
    last-resort handler); other threads' records are left alone."""
    capture = _ThreadRecords()
    loggers = [logging.getLogger(name) for name in _YOURDFPY_LOGGERS]
    for logger in loggers:
        logger.addFilter(capture)
    try:
        yield capture.records
    finally:
        for logger in loggers:
            logger.removeFilter(capture)


def _load_urdf(path: Path) -> tuple[yourdfpy.URDF, str | None]:
    """The parsed URDF and, if the file is not well-formed XML but yourdfpy recovered it, the
    XML problem (else None)."""
    if not path.is_file():
        raise RobotModelError(f"URDF file not found: {path}")
    with _yourdfpy_log_captured() as records:
        try:
            urdf = yourdfpy.URDF.load(
                str(path),
                load_meshes=False,
                build_scene_graph=False,
                build_collision_scene_graph=False,
                load_collision_meshes=False,
            )
        except Exception as exc:  # yourdfpy raises TypeError, KeyError, ... on bad input
            raise RobotModelError(f"cannot parse URDF {path}: {_parse_problem(path, exc)}") from exc
    if urdf.robot is None or not urdf.robot.links:
        raise RobotModelError(f"cannot parse URDF {path}: no <robot> with links found")
    messages = [r.getMessage() for r in records]
    problem = None
    if _RECOVERED in messages:
        # lxml's message comes first, e.g. "Extra content at the end of the document, line 2,
        # column 41 (robot.urdf, line 2)"; the file name in parentheses is ours to give.
        first = next((m for m in messages if m != _RECOVERED), "")
        problem = re.sub(r"\s*\([^()]*, line \d+\)$", "", first) or "unknown problem"
    return urdf, problem


def _parse_problem(path: Path, exc: Exception) -> str:
    """A readable reason why yourdfpy could not read the file, naming the joint or link."""
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as xml_exc:
        return f"not valid XML ({xml_exc})"
    except OSError as os_exc:
        return f"cannot read the file ({os_exc})"
    if root.tag != "robot":
        return f"the top element is <{root.tag}>, not <robot>"
    problem = _xml_problem(root)
    if problem is not None:
        return problem
    if isinstance(exc, KeyError):
        return f"missing attribute {exc}"
    return f"{type(exc).__name__}: {exc}"


# Numeric attributes yourdfpy reads: (element path below a joint or link, attribute, count).
_JOINT_NUMBERS = (
    ("origin", "xyz", 3),
    ("origin", "rpy", 3),
    ("axis", "xyz", 3),
    ("limit", "lower", 1),
    ("limit", "upper", 1),
    ("limit", "effort", 1),
    ("limit", "velocity", 1),
    ("dynamics", "damping", 1),
    ("dynamics", "friction", 1),
    ("mimic", "multiplier", 1),
    ("mimic", "offset", 1),
)
_LINK_NUMBERS = (
    ("inertial/origin", "xyz", 3),
    ("inertial/origin", "rpy", 3),
    ("inertial/mass", "value", 1),
    ("visual/origin", "xyz", 3),
    ("visual/origin", "rpy", 3),
    ("collision/origin", "xyz", 3),
    ("collision/origin", "rpy", 3),
    ("visual/geometry/box", "size", 3),
    ("collision/geometry/box", "size", 3),
    ("visual/geometry/sphere", "radius", 1),
    ("collision/geometry/sphere", "radius", 1),
    ("visual/geometry/cylinder", "radius", 1),
    ("visual/geometry/cylinder", "length", 1),
    ("collision/geometry/cylinder", "radius", 1),
    ("collision/geometry/cylinder", "length", 1),
    ("visual/geometry/mesh", "scale", 3),
    ("collision/geometry/mesh", "scale", 3),
)


def _total_mass(urdf: yourdfpy.URDF) -> float | None:
    """Sum of the links' inertial masses [kg], or None if the URDF gives none."""
    masses = [
        float(link.inertial.mass)
        for link in urdf.robot.links
        if link.inertial is not None and link.inertial.mass is not None
    ]
    total = sum(masses)
    return total if masses and math.isfinite(total) and total > 0 else None


def _xml_problem(root: ET.Element) -> str | None:
    """The first structural problem of a <robot> that yourdfpy chokes on, naming the element."""
    for kind, numbers in (("link", _LINK_NUMBERS), ("joint", _JOINT_NUMBERS)):
        for index, element in enumerate(root.findall(kind)):
            name = element.get("name")
            if not name:
                return f"<{kind}> number {index + 1} has no name"
            if kind == "joint":
                if element.get("type") is None:
                    return f"joint '{name}' has no type"
                for role in ("parent", "child"):
                    tag = element.find(role)
                    if tag is None or not tag.get("link"):
                        return f"joint '{name}' has no <{role} link=...>"
            for where, attribute, count in numbers:
                for tag in element.findall(where):
                    text = tag.get(attribute)
                    if text is None:
                        continue
                    try:
                        values = [float(v) for v in text.split()]
                    except ValueError:
                        values = []
                    if len(values) != count:
                        expected = "a number" if count == 1 else f"{count} numbers"
                        return (
                            f"{kind} '{name}': <{where} {attribute}=\"{text}\"> is not {expected}"
                        )
    return None


def _find_legs(
    path: Path, root: str, joints: Sequence[yourdfpy.Joint], links: dict[str, yourdfpy.Link]
) -> list[_FoundLeg]:
    """All four legs, in URDF order."""
    by_parent: dict[str, list[yourdfpy.Joint]] = {}
    for joint in joints:
        by_parent.setdefault(joint.parent, []).append(joint)

    # Every root-to-leaf path, as the list of joints on it.
    paths: list[list[yourdfpy.Joint]] = []
    stack: list[tuple[str, list[yourdfpy.Joint]]] = [(root, [])]
    while stack:
        link, on_path = stack.pop()
        below = by_parent.get(link, [])
        if not below:
            paths.append(on_path)
        for joint in reversed(below):
            stack.append((joint.child, on_path + [joint]))

    # Chains: sequences of non-fixed joints, minus those that start a longer chain.
    chains: dict[tuple[str, ...], list[yourdfpy.Joint]] = {}
    for on_path in paths:
        key = tuple(j.name for j in on_path if j.type != "fixed")
        chains.setdefault(key, on_path)
    keys = [
        key
        for key in chains
        if key and not any(other[: len(key)] == key and other != key for other in chains)
    ]
    legs = [key for key in keys if len(key) == JOINTS_PER_LEG]
    if len(legs) != NUM_LEGS or len(keys) != len(legs):
        described = "; ".join(_describe_chain(chains[key]) for key in keys) or "none"
        raise RobotModelError(
            f"{path}: gaitlab needs a quadruped with exactly four legs of three revolute "
            f"joints, found {len(keys)} joint chain(s) from the root link '{root}' "
            f"({len(legs)} with 3 joints): {described}"
        )
    used = [name for key in legs for name in key]
    if len(set(used)) != len(used):
        raise RobotModelError(f"{path}: legs share joints ({_describe_chains(legs)})")

    found = []
    for key in legs:
        on_path = chains[key]
        movable = [j for j in on_path if j.type != "fixed"]
        for joint in movable:
            if joint.mimic is not None:
                raise RobotModelError(
                    f"{path}: leg joint '{joint.name}' is a mimic joint (of "
                    f"'{joint.mimic.joint}'); gaitlab needs three independent joints per leg"
                )
            if joint.type not in _LEG_JOINT_TYPES:
                raise RobotModelError(
                    f"{path}: leg joint '{joint.name}' is {joint.type}; gaitlab legs need "
                    "revolute or continuous joints"
                )
        # Compose the fixed origins between consecutive leg joints.
        origins = []
        transform = np.eye(4)
        for joint in on_path:
            transform = transform @ _origin(joint)
            if joint.type != "fixed":
                origins.append(transform)
                transform = np.eye(4)
            if joint is movable[-1]:
                break
        foot_link, foot_offset, radius = _find_foot(path, movable[-1], by_parent, links)
        found.append(
            _FoundLeg(
                joints=(movable[0], movable[1], movable[2]),
                origins=np.stack(origins),
                foot_link=foot_link,
                foot_offset=foot_offset,
                foot_radius=radius,
            )
        )
    return found


def _describe_chain(on_path: Sequence[yourdfpy.Joint]) -> str:
    movable = [j for j in on_path if j.type != "fixed"]
    text = f"{len(movable)}-DoF [" + ", ".join(j.name for j in movable) + "]"
    mimics = [j.name for j in movable if j.mimic is not None]
    if mimics:
        text += f" (mimic joints: {', '.join(mimics)})"
    return text


def _describe_chains(keys: Sequence[tuple[str, ...]]) -> str:
    return "; ".join("[" + ", ".join(key) + "]" for key in keys)


def _origin(joint: yourdfpy.Joint) -> np.ndarray:
    return np.eye(4) if joint.origin is None else np.asarray(joint.origin, dtype=float)


def _axis(path: Path, joint: yourdfpy.Joint) -> np.ndarray:
    axis = np.array([1.0, 0.0, 0.0]) if joint.axis is None else np.asarray(joint.axis, float)
    norm = float(np.linalg.norm(axis))
    if not norm > 1e-12:
        raise RobotModelError(f"{path}: joint '{joint.name}' has a zero-length axis")
    return axis / norm


def _limit(joint: yourdfpy.Joint, which: str) -> float:
    """Joint limit [rad, N m or rad/s]; +-inf when absent (and for continuous positions)."""
    limit = joint.limit
    if which in ("lower", "upper"):
        if joint.type == "continuous" or limit is None or _has_reversed_limits(joint):
            return -math.inf if which == "lower" else math.inf
        lower, upper = limit.lower, limit.upper
        if lower is None and upper is None:
            return -math.inf if which == "lower" else math.inf
        value = lower if which == "lower" else upper
        return 0.0 if value is None else float(value)  # URDF default for a missing bound
    value = None if limit is None else getattr(limit, which)
    return math.inf if value is None else float(value)


def _has_reversed_limits(joint: yourdfpy.Joint) -> bool:
    """lower > upper: PyBullet loads such a joint without limits, and so does gaitlab."""
    limit = joint.limit
    if joint.type not in ("revolute", "prismatic") or limit is None:
        return False
    return limit.lower is not None and limit.upper is not None and limit.lower > limit.upper


def _check_numbers(path: Path, leg: _FoundLeg) -> None:
    """Every number of a leg is finite (yourdfpy reads "nan" and "inf" as numbers)."""
    for joint, origin in zip(leg.joints, leg.origins, strict=True):
        if not np.isfinite(origin).all():
            raise RobotModelError(f"{path}: joint '{joint.name}': origin is not finite")
        if joint.axis is not None and not np.isfinite(np.asarray(joint.axis, float)).all():
            raise RobotModelError(f"{path}: joint '{joint.name}': axis is not finite")
        limit = joint.limit
        for attribute in ("lower", "upper", "effort", "velocity"):
            value = None if limit is None else getattr(limit, attribute)
            if value is not None and math.isnan(value):
                raise RobotModelError(f"{path}: joint '{joint.name}': limit {attribute} is NaN")
    if not np.isfinite(leg.foot_offset).all():
        raise RobotModelError(f"{path}: foot link '{leg.foot_link}': position is not finite")
    if not (math.isfinite(leg.foot_radius) and leg.foot_radius >= 0):
        raise RobotModelError(
            f"{path}: foot link '{leg.foot_link}': collision sphere radius {leg.foot_radius} "
            "is not a length >= 0"
        )


def _find_foot(
    path: Path,
    knee: yourdfpy.Joint,
    by_parent: dict[str, list[yourdfpy.Joint]],
    links: dict[str, yourdfpy.Link],
) -> tuple[str, np.ndarray, float]:
    """Foot link, foot point in the knee frame [m] and foot radius [m] below ``knee``."""
    spheres: list[tuple[float, str, np.ndarray, float]] = []
    reached: list[tuple[int, float, str, np.ndarray]] = []
    stack = [(knee.child, np.eye(4), 0)]
    while stack:
        link, transform, depth = stack.pop()
        reached.append((depth, float(np.linalg.norm(transform[:3, 3])), link, transform[:3, 3]))
        for collision in links[link].collisions:
            sphere = collision.geometry.sphere if collision.geometry is not None else None
            if sphere is None:
                continue
            local = np.eye(4) if collision.origin is None else collision.origin
            centre = (transform @ local)[:3, 3]
            spheres.append((float(np.linalg.norm(centre)), link, centre, float(sphere.radius)))
        for joint in by_parent.get(link, []):
            if joint.type == "fixed":
                stack.append((joint.child, transform @ _origin(joint), depth + 1))
    if spheres:
        _, link, centre, radius = max(spheres, key=lambda s: s[0])
        return link, centre.copy(), radius
    _, _, link, point = max(reached, key=lambda r: (r[0], r[1]))
    return link, point.copy(), 0.0


def _classify_legs(path: Path, found: Sequence[_FoundLeg]) -> dict[int, int]:
    """Map paper leg index -> index in ``found`` from the hip positions at q = 0."""
    hips = np.array([leg.origins[0][:3, 3] for leg in found])
    mean_x = hips[:, 0].mean()
    corners: dict[int, int] = {}
    for i, (leg, hip) in enumerate(zip(found, hips, strict=True)):
        if abs(hip[0] - mean_x) < 1e-9 or abs(hip[1]) < 1e-9:
            raise RobotModelError(
                f"{path}: cannot tell whether leg '{leg.joints[0].name}' is front/hind and "
                f"left/right: hip at x={hip[0]:.3f} m (legs' mean {mean_x:.3f} m), "
                f"y={hip[1]:.3f} m (the root link frame must be x forward, y left, z up)"
            )
        index = leg_index_for_corner(front=bool(hip[0] > mean_x), left=bool(hip[1] > 0))
        if index in corners:
            other = found[corners[index]].joints[0].name
            raise RobotModelError(
                f"{path}: two legs on the same corner ({LEG_NAMES[index]}): joints "
                f"'{other}' and '{leg.joints[0].name}'"
            )
        corners[index] = i
    return corners


def _check_link_lengths(path: Path, leg: _FoundLeg) -> None:
    knee_offset = leg.origins[2][:3, 3]
    if np.linalg.norm(knee_offset) < _MIN_LINK_LENGTH:
        raise RobotModelError(
            f"{path}: zero-length link between joints '{leg.joints[1].name}' and "
            f"'{leg.joints[2].name}' (the thigh)"
        )
    if np.linalg.norm(leg.foot_offset) < _MIN_LINK_LENGTH:
        raise RobotModelError(
            f"{path}: zero-length link between joint '{leg.joints[2].name}' and the foot "
            f"'{leg.foot_link}' (the shank)"
        )


def _tokens(name: str) -> list[str]:
    return [t for t in re.split(r"[^0-9A-Za-z]+", name) if t]


def _urdf_leg_names(legs: Sequence[_FoundLeg]) -> tuple[str, ...]:
    """The URDF's own leg names: name tokens shared by a leg's joints and foot, not by all legs.

    "FR_hip_joint", "FR_upper_joint", "FR_lower_joint", "FR_toe" -> "FR";
    "torso_to_abduct_fr_j", ..., "toe_fr" -> "fr". Falls back to the first joint's name.
    """
    per_leg = []
    for leg in legs:
        names = [j.name for j in leg.joints] + [leg.foot_link]
        common = set(_tokens(names[0])).intersection(*(_tokens(n) for n in names[1:]))
        per_leg.append((names, common))
    everywhere = set.intersection(*(common for _, common in per_leg))
    result = []
    for names, common in per_leg:
        own = [t for t in _tokens(names[0]) if t in common and t not in everywhere]
        result.append("_".join(dict.fromkeys(own)) if own else names[0])
    return tuple(result)
