"""Servo calibration of one robot: a JSON data file, never Python source.

For each of the 12 leg joints (by URDF joint name, in gaitlab leg order RF, LF, RH, LH x
abduction, hip, knee) the file gives the mapping from the URDF joint angle to the angle the
servo is commanded with, the joint limits and a speed limit::

    servo = direction * scale * (urdf - offset)        urdf = offset + servo / (direction * scale)

* ``offset`` [rad]: the URDF angle at which the servo reads 0 (horn mounting offset).
* ``direction`` (+1 or -1): -1 where the servo turns the other way round than the URDF axis.
* ``scale`` [-]: servo radians per joint radian (a gear or linkage ratio; 1 for a direct drive).
* ``lower`` / ``upper`` [rad]: allowed URDF angles; by default the URDF limits narrowed by
  :data:`DEFAULT_LIMIT_MARGIN` on each side. They may narrow the URDF range, never widen it.
* ``max_speed`` [rad/s]: the fastest a target may move (joint side).
* ``rest`` [rad]: the URDF angle the firmware parks at before removing torque.

File format (``format`` and ``version`` are checked)::

    {"format": "gaitlab-calibration", "version": 1, "robot": "a1",
     "joints": {"FR_hip_joint": {"offset": 0.0, "direction": 1, "scale": 1.0,
                                 "lower": -0.75, "upper": 0.75, "max_speed": 8.0,
                                 "rest": 0.0}, ...}}

All arrays are (4, 3) in gaitlab leg order; the mapping functions work on (..., 4, 3).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gaitlab.atomicfile import atomic_write_text
from gaitlab.core.legs import JOINTS_PER_LEG, NUM_LEGS
from gaitlab.errors import GaitlabError
from gaitlab.robot.model import RobotModel

__all__ = [
    "CALIBRATION_FORMAT",
    "CALIBRATION_VERSION",
    "DEFAULT_LIMIT_MARGIN",
    "DEFAULT_MAX_SPEED",
    "Calibration",
    "CalibrationError",
    "default_calibration",
    "default_calibration_path",
    "load_calibration",
    "save_calibration",
]

CALIBRATION_FORMAT = "gaitlab-calibration"
CALIBRATION_VERSION = 1

DEFAULT_LIMIT_MARGIN = 0.05
"""Default limits stay this far [rad] (2.9 deg) inside the URDF limits."""

DEFAULT_MAX_SPEED = 8.0
"""Default joint speed limit [rad/s]: hobby and mid-size servos reach 6-10 rad/s; the URDF's
velocity limit is used where it is lower."""

CONTINUOUS_LIMIT = math.pi
"""Default limit [rad] (+-) of a continuous joint (the URDF gives none)."""

REST_HEIGHT_FRACTION = 0.6
"""The default rest pose is the neutral stance at this fraction of the nominal body height."""

WIRE_RANGE = 6.5
"""Servo angles must stay within +-this [rad] to fit the wire format (int16 x 2e-4 rad)."""

_KEYS = ("offset", "direction", "scale", "lower", "upper", "max_speed", "rest")


class CalibrationError(GaitlabError):
    """A calibration file cannot be read, parsed or validated, or cannot be written."""


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    if a.shape != (NUM_LEGS, JOINTS_PER_LEG):
        raise CalibrationError(f"calibration arrays must have shape (4, 3), got {a.shape}")
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class Calibration:
    """Mapping URDF angle <-> servo angle, limits and speed limits of the 12 leg joints.

    Build it with :func:`default_calibration` or :func:`load_calibration`; change it with
    :meth:`replace` (which validates again). Arrays are (4, 3), read-only.
    """

    robot: str
    """Robot name the calibration belongs to (informative)."""
    joint_names: tuple[tuple[str, str, str], ...]
    """(4, 3) URDF joint names, gaitlab leg order."""
    offset: np.ndarray
    """URDF angle at which the servo reads 0 [rad]."""
    direction: np.ndarray
    """+1 or -1: sense of the servo relative to the URDF joint axis."""
    scale: np.ndarray
    """Servo radians per joint radian [-], positive."""
    lower: np.ndarray
    """Lowest allowed URDF angle [rad]."""
    upper: np.ndarray
    """Highest allowed URDF angle [rad]."""
    max_speed: np.ndarray
    """Fastest allowed target speed [rad/s] (joint side)."""
    rest: np.ndarray
    """URDF angles of the rest (parking) pose [rad]."""

    def __post_init__(self) -> None:
        for key in _KEYS:
            object.__setattr__(self, key, _frozen(getattr(self, key)))
        names = tuple(tuple(str(n) for n in leg) for leg in self.joint_names)
        if len(names) != NUM_LEGS or any(len(leg) != JOINTS_PER_LEG for leg in names):
            raise CalibrationError("calibration joint_names must be 4 legs x 3 names")
        object.__setattr__(self, "joint_names", names)
        for (i, j), name in np.ndenumerate(np.array(names, dtype=object)):
            self._check_joint(name, {k: float(getattr(self, k)[i, j]) for k in _KEYS})

    @staticmethod
    def _check_joint(name: str, v: dict[str, float]) -> None:
        for key, value in v.items():
            if not math.isfinite(value):
                raise CalibrationError(f"joint {name}: '{key}' must be finite, got {value}")
        if v["direction"] not in (-1.0, 1.0):
            raise CalibrationError(
                f"joint {name}: 'direction' must be 1 or -1, got {v['direction']}"
            )
        if not v["scale"] > 0:
            raise CalibrationError(f"joint {name}: 'scale' must be positive, got {v['scale']}")
        if not v["lower"] < v["upper"]:
            raise CalibrationError(
                f"joint {name}: 'lower' ({v['lower']}) must be below 'upper' ({v['upper']})"
            )
        if not v["max_speed"] > 0:
            raise CalibrationError(
                f"joint {name}: 'max_speed' must be positive [rad/s], got {v['max_speed']}"
            )
        if not v["lower"] <= v["rest"] <= v["upper"]:
            raise CalibrationError(
                f"joint {name}: 'rest' ({v['rest']}) is outside [{v['lower']}, {v['upper']}]"
            )
        for key in ("lower", "upper"):
            servo = v["direction"] * v["scale"] * (v[key] - v["offset"])
            if abs(servo) > WIRE_RANGE:
                raise CalibrationError(
                    f"joint {name}: '{key}' maps to servo angle {servo:+.3f} rad, beyond the "
                    f"wire range +-{WIRE_RANGE} rad (check 'offset' and 'scale')"
                )

    # -- mapping, vectorised over (..., 4, 3) --------------------------------------------

    def urdf_to_servo(self, q: np.ndarray) -> np.ndarray:
        """URDF joint angles (..., 4, 3) [rad] -> servo angles (..., 4, 3) [rad]."""
        return self.direction * self.scale * (np.asarray(q, dtype=float) - self.offset)

    def servo_to_urdf(self, servo: np.ndarray) -> np.ndarray:
        """Servo angles (..., 4, 3) [rad] -> URDF joint angles (..., 4, 3) [rad]."""
        return self.offset + np.asarray(servo, dtype=float) / (self.direction * self.scale)

    def servo_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper), each (4, 3): the joint limits as servo angles [rad]."""
        a, b = self.urdf_to_servo(self.lower), self.urdf_to_servo(self.upper)
        return np.minimum(a, b), np.maximum(a, b)

    def servo_max_speed(self) -> np.ndarray:
        """(4, 3) speed limits on the servo side [rad/s]."""
        return self.max_speed * self.scale

    def clamp(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Clamp URDF angles (..., 4, 3) into [lower, upper].

        Returns:
            (clamped angles, boolean mask of the entries that were changed).
        """
        q = np.asarray(q, dtype=float)
        clamped = np.clip(q, self.lower, self.upper)
        return clamped, clamped != q

    def replace(self, **changes: Any) -> Calibration:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    # -- files -----------------------------------------------------------------------------

    def to_json(self) -> str:
        """The file text (joints in gaitlab leg order)."""
        joints: dict[str, dict[str, float | int]] = {}
        for i in range(NUM_LEGS):
            for j in range(JOINTS_PER_LEG):
                entry: dict[str, float | int] = {}
                for key in _KEYS:
                    value = float(getattr(self, key)[i, j])
                    entry[key] = int(value) if key == "direction" else value
                joints[self.joint_names[i][j]] = entry
        doc = {
            "format": CALIBRATION_FORMAT,
            "version": CALIBRATION_VERSION,
            "robot": self.robot,
            "joints": joints,
        }
        return json.dumps(doc, indent=2) + "\n"

    @classmethod
    def from_json(cls, text: str, model: RobotModel, *, source: str = "calibration") -> Calibration:
        """Parse and validate file text for ``model``.

        Raises:
            CalibrationError: naming the file, the joint and the key at fault.
        """
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            raise CalibrationError(f"{source}: not valid JSON ({exc})") from None
        if not isinstance(doc, dict):
            raise CalibrationError(f"{source}: expected a JSON object at the top")
        if doc.get("format") != CALIBRATION_FORMAT:
            raise CalibrationError(f"{source}: 'format' must be '{CALIBRATION_FORMAT}'")
        if doc.get("version") != CALIBRATION_VERSION:
            raise CalibrationError(
                f"{source}: unsupported 'version' {doc.get('version')!r} "
                f"(this gaitlab reads {CALIBRATION_VERSION})"
            )
        joints = doc.get("joints")
        if not isinstance(joints, dict):
            raise CalibrationError(f"{source}: 'joints' must be an object keyed by joint name")
        expected = [n for leg in model.joint_names for n in leg]
        unknown = [n for n in joints if n not in expected]
        if unknown:
            raise CalibrationError(
                f"{source}: unknown joint {unknown[0]!r} (robot {model.name} has "
                f"{', '.join(expected)})"
            )
        missing = [n for n in expected if n not in joints]
        if missing:
            raise CalibrationError(f"{source}: joint {missing[0]!r} is missing")
        arrays = {key: np.zeros((NUM_LEGS, JOINTS_PER_LEG)) for key in _KEYS}
        urdf_lo, urdf_hi = model.joint_lower, model.joint_upper
        for i, leg in enumerate(model.joint_names):
            for j, name in enumerate(leg):
                entry = joints[name]
                if not isinstance(entry, dict):
                    raise CalibrationError(f"{source}: joint {name}: expected an object")
                extra = [k for k in entry if k not in _KEYS]
                if extra:
                    raise CalibrationError(
                        f"{source}: joint {name}: unknown key {extra[0]!r} "
                        f"(keys: {', '.join(_KEYS)})"
                    )
                for key in _KEYS:
                    if key not in entry:
                        raise CalibrationError(f"{source}: joint {name}: key '{key}' is missing")
                    value = entry[key]
                    if isinstance(value, bool) or not isinstance(value, int | float):
                        raise CalibrationError(
                            f"{source}: joint {name}: '{key}' must be a number, got {value!r}"
                        )
                    arrays[key][i, j] = float(value)
                if arrays["lower"][i, j] < urdf_lo[i, j] - 1e-9:
                    raise CalibrationError(
                        f"{source}: joint {name}: 'lower' {arrays['lower'][i, j]} is below the "
                        f"URDF limit {urdf_lo[i, j]:.4f} rad"
                    )
                if arrays["upper"][i, j] > urdf_hi[i, j] + 1e-9:
                    raise CalibrationError(
                        f"{source}: joint {name}: 'upper' {arrays['upper'][i, j]} is above the "
                        f"URDF limit {urdf_hi[i, j]:.4f} rad"
                    )
        robot = doc.get("robot", model.name)
        try:
            return cls(robot=str(robot), joint_names=model.joint_names, **arrays)
        except CalibrationError as exc:
            raise CalibrationError(f"{source}: {exc}") from None


def default_calibration(
    model: RobotModel,
    *,
    margin: float = DEFAULT_LIMIT_MARGIN,
    max_speed: float = DEFAULT_MAX_SPEED,
) -> Calibration:
    """Identity mapping (offset 0, direction +1, scale 1), URDF limits narrowed by ``margin``
    [rad], speed limit ``max_speed`` [rad/s] (or the URDF's, if lower), rest pose crouched."""
    if not (math.isfinite(margin) and margin >= 0):
        raise CalibrationError(f"margin: must be >= 0 rad, got {margin}")
    if not (math.isfinite(max_speed) and max_speed > 0):
        raise CalibrationError(f"max_speed: must be positive [rad/s], got {max_speed}")
    lo = np.where(np.isfinite(model.joint_lower), model.joint_lower, -CONTINUOUS_LIMIT)
    hi = np.where(np.isfinite(model.joint_upper), model.joint_upper, CONTINUOUS_LIMIT)
    room = np.minimum(margin, 0.25 * (hi - lo))  # a tiny range keeps half of itself
    lower, upper = lo + room, hi - room
    speed = np.minimum(max_speed, model.velocity_limits)
    speed = np.where(np.isfinite(speed) & (speed > 0), speed, max_speed)
    ones = np.ones((NUM_LEGS, JOINTS_PER_LEG))
    return Calibration(
        robot=model.name,
        joint_names=model.joint_names,
        offset=0 * ones,
        direction=ones,
        scale=ones,
        lower=lower,
        upper=upper,
        max_speed=speed,
        rest=_default_rest(model, lower, upper),
    )


def _default_rest(model: RobotModel, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """A crouch: the neutral stance at a low body height, clipped into the limits."""
    try:
        height = REST_HEIGHT_FRACTION * model.nominal_body_height
        ik = model.ik.solve(model.neutral_feet(height))
        q = ik.q if bool(np.all(ik.ok)) else np.zeros((NUM_LEGS, JOINTS_PER_LEG))
    except GaitlabError:
        q = np.zeros((NUM_LEGS, JOINTS_PER_LEG))
    return np.clip(np.nan_to_num(q), lower, upper)


def default_calibration_path(model: RobotModel) -> Path:
    """Where a robot's calibration lives by default:
    ``$GAITLAB_CONFIG_DIR/calibration/<robot>.json`` (default config dir ``~/.config/gaitlab``)."""
    base = os.environ.get("GAITLAB_CONFIG_DIR") or os.path.join("~", ".config", "gaitlab")
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in model.name) or "robot"
    return Path(base).expanduser() / "calibration" / f"{safe}.json"


def load_calibration(path: str | os.PathLike[str], model: RobotModel) -> Calibration:
    """Read and validate a calibration file for ``model``. A failed load changes nothing.

    Raises:
        CalibrationError: unreadable file, bad JSON, a missing/unknown joint or key, or a value
            out of range (the message names the file, joint and key).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise CalibrationError(f"{path}: cannot read the calibration ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise CalibrationError(f"{path}: not a UTF-8 text file") from None
    return Calibration.from_json(text, model, source=str(path))


def save_calibration(calibration: Calibration, path: str | os.PathLike[str]) -> None:
    """Write the calibration atomically (the old file stays intact if anything fails).

    Raises:
        CalibrationError: the file cannot be written.
    """
    try:
        # A calibration folder is gaitlab's own data folder: create it (as before).
        atomic_write_text(path, calibration.to_json(), create_parents=True)
    except OSError as exc:  # an OutputFileError, whose message names the path
        raise CalibrationError(f"calibration not saved: {exc}") from None
