"""Reading a quadruped's legs from a URDF file (for :class:`gaitlab.robot.model.RobotModel`).

Leg detection rules:

- The body is the root link (the only link that is no joint's child); the body frame is its frame.
- A *chain* is the sequence of non-fixed joints from the root to a leaf link; chains that are
  the start of a longer chain (side branches such as A1's ``FR_upper_shoulder``) are dropped.
  A leg is a chain of exactly three revolute or continuous joints; there must be four.
- The foot is found among the links reached from the third joint's child through fixed joints
  only: the collision sphere farthest from the knee if there is one (foot point = sphere centre,
  foot radius = its radius), else the deepest such link farthest from the knee (its origin,
  radius 0).
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yourdfpy

from gaitlab.core.kinematics import LegChains
from gaitlab.core.legs import IS_FRONT, IS_LEFT, JOINTS_PER_LEG, LEG_NAMES, NUM_LEGS
from gaitlab.errors import KinematicsError, RobotModelError

__all__ = ["leg_index_for_corner", "leniency_notes", "read_legs"]

_LEG_JOINT_TYPES = ("revolute", "continuous")
_MIN_LINK_LENGTH = 1e-6  # [m]


def leg_index_for_corner(front: bool, left: bool) -> int:
    """Index in :data:`~gaitlab.core.legs.LEG_NAMES` of the leg at a body corner.

    The one place where a leg's position on the body is turned into the paper's leg order.
    """
    (index,) = np.flatnonzero((front == IS_FRONT) & (left == IS_LEFT))
    return int(index)


@dataclass(frozen=True)
class _FoundLeg:
    """A leg as found in the URDF, before it is put in paper order."""

    joints: tuple[yourdfpy.Joint, yourdfpy.Joint, yourdfpy.Joint]
    origins: np.ndarray  # (3, 4, 4)
    foot_link: str
    foot_offset: np.ndarray  # (3,)
    foot_radius: float


def read_legs(path: Path, urdf: yourdfpy.URDF) -> dict[str, Any]:
    """The four legs of a parsed URDF in paper order (the rules: module docstring), as the
    keyword arguments of :class:`~gaitlab.robot.model.RobotModel` (all but ``urdf_path``;
    ``name`` is the URDF's robot name, else the file's stem).

    Raises:
        RobotModelError: the file does not describe four legs of three revolute joints (the
            message names the file and what was found).
    """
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
    return {
        "name": robot.name or path.stem,
        "chains": chains,
        "joint_names": tuple(tuple(j.name for j in leg.joints) for leg in legs),
        "actuated_joint_names": tuple(urdf.actuated_joint_names),
        "foot_links": tuple(leg.foot_link for leg in legs),
        "foot_radius": np.array([leg.foot_radius for leg in legs]),
        "effort_limits": np.array([[_limit(j, "effort") for j in leg.joints] for leg in legs]),
        "velocity_limits": np.array([[_limit(j, "velocity") for j in leg.joints] for leg in legs]),
        "body_link": root,
        "urdf_leg_names": _urdf_leg_names(legs),
        "mass": _total_mass(urdf),
    }


def leniency_notes(urdf: yourdfpy.URDF, xml_problem: str | None) -> list[str]:
    """What loading ``urdf`` had to forgive, one note each (empty when nothing): XML that
    yourdfpy recovered, joints with the lower limit above the upper."""
    notes = []
    if xml_problem is not None:
        notes.append(f"not well-formed XML ({xml_problem}), read as yourdfpy recovers it")
    reversed_limits = [
        f"'{j.name}' ({j.limit.lower:g} > {j.limit.upper:g})"
        for j in urdf.robot.joints
        if _has_reversed_limits(j)
    ]
    if reversed_limits:
        notes.append(
            f"joint(s) {', '.join(reversed_limits)} have the lower limit above the upper "
            "limit; loaded as unlimited, as PyBullet does"
        )
    return notes


def _total_mass(urdf: yourdfpy.URDF) -> float | None:
    """Sum of the links' inertial masses [kg], or None if the URDF gives none."""
    masses = [
        float(link.inertial.mass)
        for link in urdf.robot.links
        if link.inertial is not None and link.inertial.mass is not None
    ]
    total = sum(masses)
    return total if masses and math.isfinite(total) and total > 0 else None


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
