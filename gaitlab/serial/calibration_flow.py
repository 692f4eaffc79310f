"""The guided servo calibration as data and pure functions (no GUI, no threads, no I/O).

Joint by joint the user goes through the steps of :data:`NEXT_STEP`: jog the joint to its
mechanical zero and *set the zero*, make a small move to *check the direction*, jog to each end
and *set the limits*. Every edit returns a new :class:`Calibration` (the old one is untouched; a
refused edit raises :class:`CalibrationError` naming the joint and the value).

The mapping is ``servo = direction * scale * (urdf - offset)``. A change made while the robot
holds a pose must not move it: the held URDF pose is rebased so that every servo command stays
the same, ``q_new = new.servo_to_urdf(old.urdf_to_servo(q_old))`` (:func:`rebase_pose`).

* **Set the zero** (:func:`set_zero`): the joint physically sits at the reference angle ``ref``
  (0 = the URDF zero) while ``q_cmd`` is commanded: ``offset_new = offset_old + ref - q_cmd``,
  so the same servo command now means ``ref``.
* **Flip the direction** (:func:`flip_direction`): the mapping is mirrored about ``pivot``
  (the reference angle of the zero just set): ``direction_new = -direction``,
  ``offset_new = 2 pivot - offset``. The servo angle that meant ``pivot`` still does, so the
  zero survives, and every other URDF angle ``q`` becomes ``2 pivot - q`` (what the joint
  really did). Flipping twice about the same pivot gives the calibration back.
* **Limits** (:func:`set_limit`): from the commanded angle; they may only narrow the range in
  force (which the default calibration and the file loader already keep inside the URDF's).

Joints are addressed as ``(leg, joint)`` in gaitlab leg order (RF, LF, RH, LH x abduction, hip,
knee); poses are (4, 3) URDF angles [rad].
"""

from __future__ import annotations

import enum
import math

import numpy as np

from gaitlab.core.legs import JOINTS_PER_LEG, LEG_NAMES, NUM_LEGS
from gaitlab.serial.calibration import Calibration, CalibrationError

__all__ = [
    "DIRECTION_CHECK_MOVE",
    "NEXT_STEP",
    "REBASE_TOLERANCE",
    "STEP_INSTRUCTIONS",
    "CalibrationStep",
    "Joint",
    "check_jog",
    "check_joint",
    "check_move",
    "direction_check_delta",
    "flip_direction",
    "jog_joint",
    "joint_label",
    "rebase_pose",
    "same_calibration",
    "set_limit",
    "set_zero",
]

Joint = tuple[int, int]
"""(leg index 0..3, joint index 0..2) in gaitlab order."""

DIRECTION_CHECK_MOVE = 0.05
"""Size [rad] of the direction check's move (2.9 deg: visible, harmless)."""

REBASE_TOLERANCE = 1e-9
"""A rebased angle this far [rad] beyond a limit is float rounding, not a move (it is put on the
limit); anything farther is refused."""

_KEYS = ("offset", "direction", "scale", "lower", "upper", "max_speed", "rest")


class CalibrationStep(str, enum.Enum):
    """Where one joint is in the guided flow."""

    ZERO = "zero"
    DIRECTION = "direction"
    LIMITS = "limits"
    DONE = "done"


NEXT_STEP: dict[CalibrationStep, CalibrationStep] = {
    CalibrationStep.ZERO: CalibrationStep.DIRECTION,
    CalibrationStep.DIRECTION: CalibrationStep.LIMITS,
    CalibrationStep.LIMITS: CalibrationStep.DONE,
    CalibrationStep.DONE: CalibrationStep.DONE,
}
"""The flow as data: the step after each one."""

STEP_INSTRUCTIONS: dict[CalibrationStep, str] = {
    CalibrationStep.ZERO: (
        "**1. Zero.** Jog the joint with − / + until it physically sits at the reference angle "
        "(0 = the URDF zero; for a knee that cannot reach 0, type the angle it can reach). "
        "Then press *Set zero here*. Nothing moves: the servo keeps its command."
    ),
    CalibrationStep.DIRECTION: (
        "**2. Direction.** Press *Small move* and watch: the joint turns 0.05 rad. Did it turn "
        "the way the blue ghost shows? Yes: *It moved the right way*. No: *It moved the wrong "
        "way (flip)* (nothing moves), then check again."
    ),
    CalibrationStep.LIMITS: (
        "**3. Limits.** Jog slowly towards one mechanical end and stop short of it; press *Set "
        "lower limit* or *Set upper limit*. Do the other end. Limits can only be narrowed."
    ),
    CalibrationStep.DONE: (
        "**Done.** This joint is calibrated. Pick another joint, or press *Save calibration*."
    ),
}
"""What the user is asked to do at each step, in plain words."""


def joint_label(calibration: Calibration, joint: Joint) -> str:
    """``"RF knee (FR_calf_joint)"``: leg, joint role and URDF name."""
    leg, j = check_joint(joint)
    role = ("abduction", "hip", "knee")[j]
    return f"{LEG_NAMES[leg]} {role} ({calibration.joint_names[leg][j]})"


def check_joint(joint: Joint) -> Joint:
    """``joint`` as a valid (leg, joint) pair of ints.

    Raises:
        CalibrationError: not two integers, or out of range.
    """
    try:
        leg, j = joint
    except (TypeError, ValueError):
        raise CalibrationError(f"joint: expected (leg, joint), got {joint!r}") from None
    ints = all(isinstance(v, int | np.integer) and not isinstance(v, bool) for v in (leg, j))
    if not ints or not (0 <= leg < NUM_LEGS and 0 <= j < JOINTS_PER_LEG):
        raise CalibrationError(f"joint: expected leg 0..3 and joint 0..2, got {joint!r}")
    return int(leg), int(j)


def _finite(value: float, name: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise CalibrationError(f"{name}: expected a number, got {value!r}") from None
    if not math.isfinite(v):
        raise CalibrationError(f"{name}: must be finite, got {value!r}")
    return v


def _pose(q: np.ndarray, name: str = "pose") -> np.ndarray:
    arr = np.array(q, dtype=float)
    if arr.shape != (NUM_LEGS, JOINTS_PER_LEG) or not np.all(np.isfinite(arr)):
        raise CalibrationError(f"{name}: expected finite angles of shape (4, 3) [rad]")
    return arr


def same_calibration(a: Calibration, b: Calibration) -> bool:
    """True if ``a`` and ``b`` hold the same values (the dataclass ``==`` cannot compare
    arrays)."""
    if a is b:
        return True
    return a.joint_names == b.joint_names and all(
        np.array_equal(getattr(a, k), getattr(b, k)) for k in _KEYS
    )


def rebase_pose(old: Calibration, new: Calibration, q: np.ndarray) -> np.ndarray:
    """The URDF pose (4, 3) [rad] under ``new`` that gives the same servo commands as ``q``
    under ``old``. Joints whose mapping did not change keep their angle exactly.

    Raises:
        CalibrationError: other joints, a bad pose, or a rebased angle outside ``new``'s limits
            (the firmware would clamp it: a jump), naming the joint, the angle and the limits.
    """
    if old.joint_names != new.joint_names:
        raise CalibrationError("rebase: the calibrations are for different joints")
    q = _pose(q)
    same = (old.offset == new.offset) & (old.direction == new.direction) & (old.scale == new.scale)
    q_new = np.where(same, q, new.servo_to_urdf(old.urdf_to_servo(q)))
    low, high = q_new < new.lower - REBASE_TOLERANCE, q_new > new.upper + REBASE_TOLERANCE
    bad = np.argwhere(low | high)
    if len(bad):
        leg, j = (int(v) for v in bad[0])
        raise CalibrationError(
            f"{joint_label(new, (leg, j))}: refused, the held pose would read "
            f"{q_new[leg, j]:+.4f} rad, outside the limits [{new.lower[leg, j]:+.4f}, "
            f"{new.upper[leg, j]:+.4f}] rad (the firmware would clamp it: the joint would jump); "
            "jog it back inside first"
        )
    return np.clip(q_new, new.lower, new.upper)


def set_zero(
    calibration: Calibration, joint: Joint, q_cmd: np.ndarray, *, ref: float = 0.0
) -> Calibration:
    """The calibration in which the servo command that gives ``q_cmd`` (4, 3) [rad] means the
    URDF angle ``ref`` [rad] for ``joint``: ``offset += ref - q_cmd[joint]``.

    Raises:
        CalibrationError: bad joint, pose or reference; ``ref`` outside the joint's limits; an
            offset that puts the limits beyond the wire range.
    """
    leg, j = check_joint(joint)
    q = _pose(q_cmd, "commanded pose")
    ref = _finite(ref, "reference angle")
    lo, hi = float(calibration.lower[leg, j]), float(calibration.upper[leg, j])
    if not lo <= ref <= hi:
        raise CalibrationError(
            f"{joint_label(calibration, joint)}: reference angle {ref:+.4f} rad is outside the "
            f"limits [{lo:+.4f}, {hi:+.4f}] rad"
        )
    offset = np.array(calibration.offset)
    offset[leg, j] += ref - q[leg, j]
    return _replace(calibration, joint, offset=offset)


def flip_direction(calibration: Calibration, joint: Joint, *, pivot: float) -> Calibration:
    """The calibration with ``joint``'s direction reversed, mirrored about the URDF angle
    ``pivot`` [rad] (the reference of its zero): the servo angle that meant ``pivot`` still
    does. Its own inverse for the same pivot.

    Raises:
        CalibrationError: bad joint or pivot, or limits beyond the wire range after the flip.
    """
    leg, j = check_joint(joint)
    pivot = _finite(pivot, "pivot")
    direction, offset = np.array(calibration.direction), np.array(calibration.offset)
    direction[leg, j] = -direction[leg, j]
    offset[leg, j] = 2.0 * pivot - offset[leg, j]
    return _replace(calibration, joint, direction=direction, offset=offset)


def set_limit(calibration: Calibration, joint: Joint, side: str, q_cmd: np.ndarray) -> Calibration:
    """The calibration with ``joint``'s ``side`` ("lower" or "upper") limit at its commanded
    angle in ``q_cmd`` (4, 3) [rad]. Only narrows the range in force.

    Raises:
        CalibrationError: bad joint, side or pose; an angle outside the limits in force (that
            would widen them), crossing the other limit, or leaving the rest pose outside.
    """
    leg, j = check_joint(joint)
    if side not in ("lower", "upper"):
        raise CalibrationError(f"side: expected 'lower' or 'upper', got {side!r}")
    value = float(_pose(q_cmd, "commanded pose")[leg, j])
    name = joint_label(calibration, joint)
    lo, hi = float(calibration.lower[leg, j]), float(calibration.upper[leg, j])
    if not lo <= value <= hi:
        raise CalibrationError(
            f"{name}: {value:+.4f} rad is outside the limits in force [{lo:+.4f}, {hi:+.4f}] "
            "rad: limits can only be narrowed"
        )
    if (side == "lower" and value >= hi) or (side == "upper" and value <= lo):
        other = "upper" if side == "lower" else "lower"
        raise CalibrationError(f"{name}: a {side} limit of {value:+.4f} rad crosses the {other}")
    rest = float(calibration.rest[leg, j])
    if (side == "lower" and rest < value) or (side == "upper" and rest > value):
        raise CalibrationError(
            f"{name}: a {side} limit of {value:+.4f} rad would leave the rest (parking) angle "
            f"{rest:+.4f} rad outside; move the limit past it"
        )
    limit = np.array(getattr(calibration, side))
    limit[leg, j] = value
    return _replace(calibration, joint, **{side: limit})


def check_jog(offsets: np.ndarray, *, max_jog: float) -> np.ndarray:
    """``offsets`` (4, 3) [rad] from the held pose as a checked copy.

    Raises:
        CalibrationError: not finite, wrong shape, or some ``|offset| > max_jog``.
    """
    jog = _pose(offsets, "jog")
    if np.abs(jog).max() > max_jog:
        raise CalibrationError(f"jog: at most {max_jog} rad from the held pose")
    return jog


def check_move(calibration: Calibration, q_cmd: np.ndarray, joint: Joint, delta: float) -> float:
    """The angle ``joint`` would reach moving by ``delta`` [rad] from ``q_cmd`` (4, 3).

    Raises:
        CalibrationError: a bad input, or a target outside the joint's limits (it would be
            clamped, silently: refused instead).
    """
    leg, j = check_joint(joint)
    target = float(_pose(q_cmd, "commanded pose")[leg, j]) + _finite(delta, "move")
    lo, hi = float(calibration.lower[leg, j]), float(calibration.upper[leg, j])
    if not lo <= target <= hi:
        raise CalibrationError(
            f"{joint_label(calibration, joint)}: a move to {target:+.4f} rad is outside the "
            f"limits [{lo:+.4f}, {hi:+.4f}] rad"
        )
    return target


def jog_joint(
    offsets: np.ndarray,
    joint: Joint,
    delta: float,
    *,
    calibration: Calibration,
    q_cmd: np.ndarray,
    max_jog: float,
) -> np.ndarray:
    """New jog offsets (4, 3) [rad]: ``joint``'s offset changed by ``delta`` [rad]; refused
    (never clipped) beyond ``max_jog`` or the joint's limits.

    Raises:
        CalibrationError: as :func:`check_jog` and :func:`check_move`.
    """
    leg, j = check_joint(joint)
    jog = check_jog(offsets, max_jog=max_jog)
    check_move(calibration, q_cmd, joint, delta)
    jog[leg, j] += float(delta)
    if abs(jog[leg, j]) > max_jog + 1e-12:
        raise CalibrationError(
            f"{joint_label(calibration, joint)}: jog limit reached ({max_jog} rad from the "
            "held pose)"
        )
    jog[leg, j] = min(max(jog[leg, j], -max_jog), max_jog)  # 3 x 0.1 is 0.30000000000000004
    return jog


def direction_check_delta(calibration: Calibration, q_cmd: np.ndarray, joint: Joint) -> float:
    """The direction check's move [rad]: +:data:`DIRECTION_CHECK_MOVE`, or minus that if the
    upper limit is too close.

    Raises:
        CalibrationError: neither way fits within the limits.
    """
    for delta in (DIRECTION_CHECK_MOVE, -DIRECTION_CHECK_MOVE):
        try:
            check_move(calibration, q_cmd, joint, delta)
        except CalibrationError:
            continue
        return delta
    raise CalibrationError(
        f"{joint_label(calibration, joint)}: no room for a {DIRECTION_CHECK_MOVE} rad move "
        "either way within the limits"
    )


def _replace(calibration: Calibration, joint: Joint, **changes: np.ndarray) -> Calibration:
    """``calibration.replace(**changes)``, the error prefixed with the joint."""
    try:
        return calibration.replace(**changes)
    except CalibrationError as exc:
        raise CalibrationError(f"{joint_label(calibration, joint)}: refused: {exc}") from None
