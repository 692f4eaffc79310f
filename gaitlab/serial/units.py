"""Physical units <-> wire integers: the one place joint angles are scaled (and NaN refused).

Angles are int16 counts of :data:`ANGLE_LSB` (0.2 mrad), rounded half away from zero in double
precision, as C's ``lround(x / 2e-4)`` does (decision 1 of serial_protocol.md): numpy's
``rint`` rounds half to even, and the document's TARGETS example sits exactly on ties.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np

from gaitlab.serial.codes import ProtocolError

__all__ = [
    "ACCEL_LSB",
    "ANGLE_LSB",
    "ANGLE_NOT_AVAILABLE",
    "BATTERY_LSB",
    "GYRO_LSB",
    "MAX_ANGLE",
    "QUAT_LSB",
    "SPEED_LSB",
    "decode_angles",
    "encode_angles",
    "encode_speeds",
    "rotate_body_to_world",
    "rotate_world_to_body",
    "round_half_away",
]

ANGLE_LSB = 2e-4
"""One count of a wire angle [rad]: int16 x 2e-4 rad covers +-6.5534 rad (more than a full
turn each way) with a resolution of 0.2 mrad (0.0115 deg), finer than a 12-bit encoder."""

ANGLE_NOT_AVAILABLE = -32768
"""The int16 value of a measured angle the firmware cannot read (decoded as NaN). Never valid in
a target, a limit or a rest pose."""

MAX_ANGLE = 32767 * ANGLE_LSB
"""Largest representable angle magnitude [rad]."""

SPEED_LSB = 1e-3
"""One count of a wire speed [rad/s] (u16: up to 65.535 rad/s)."""

QUAT_LSB = 1.0 / 16384.0
"""One count of a quaternion component (int16; 1.0 = 16384, the BNO055 convention)."""

GYRO_LSB = 1e-3
"""One count of an angular rate [rad/s] (int16: +-32.767 rad/s)."""

ACCEL_LSB = 2e-3
"""One count of an acceleration [m/s^2] (int16: +-65.5 m/s^2, 6.7 g)."""

BATTERY_LSB = 1e-3
"""One count of the battery voltage [V] (u16 millivolts)."""


def round_half_away(x: np.ndarray) -> np.ndarray:
    """Round to the nearest integer, ties away from zero (C ``lround``), in float64."""
    x = np.asarray(x, dtype=np.float64)
    return np.sign(x) * np.floor(np.abs(x) + 0.5)


def encode_angles(q: Iterable[float] | np.ndarray) -> tuple[int, ...]:
    """Joint angles [rad] -> wire int16 counts of :data:`ANGLE_LSB`, rounded half away from zero.

    Raises:
        ProtocolError: a NaN/inf value, or a magnitude above :data:`MAX_ANGLE`.
    """
    values = np.asarray(q, dtype=np.float64).ravel()
    if not np.all(np.isfinite(values)):
        bad = [i for i, v in enumerate(values) if not math.isfinite(v)]
        raise ProtocolError(f"angle: NaN or infinite value at index {bad[0]} is never sent")
    counts = round_half_away(values / ANGLE_LSB)
    if np.any(np.abs(counts) > 32767):
        i = int(np.argmax(np.abs(counts)))
        raise ProtocolError(
            f"angle: {values[i]:+.4f} rad at index {i} is outside the wire range "
            f"+-{MAX_ANGLE:.4f} rad"
        )
    return tuple(int(c) for c in counts)


def decode_angles(counts: Sequence[int]) -> np.ndarray:
    """Wire int16 counts -> angles [rad]; :data:`ANGLE_NOT_AVAILABLE` becomes NaN."""
    raw = np.asarray(counts, dtype=float)
    out = raw * ANGLE_LSB
    out[raw == ANGLE_NOT_AVAILABLE] = math.nan
    return out


def encode_speeds(speeds: Iterable[float] | np.ndarray) -> tuple[int, ...]:
    """Speed limits [rad/s] -> u16 counts of :data:`SPEED_LSB` (at least 1, at most 65535).

    Raises:
        ProtocolError: a value that is not positive and finite.
    """
    values = np.asarray(speeds, dtype=float).ravel()
    if not np.all(np.isfinite(values)) or np.any(values <= 0):
        raise ProtocolError("speed limit: every value must be positive and finite")
    counts = round_half_away(values / SPEED_LSB)
    return tuple(int(c) for c in np.clip(counts, 1, 0xFFFF))


def rotate_body_to_world(wxyz: np.ndarray, v: np.ndarray) -> np.ndarray:
    """A body-frame vector (IMU gyro, accel) in the world frame, by the unit quaternion
    w, x, y, z of TELEMETRY ``imu_quat`` (world from body)."""
    w = float(wxyz[0])
    u = np.asarray(wxyz[1:], dtype=float)
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def rotate_world_to_body(wxyz: np.ndarray, v: np.ndarray) -> np.ndarray:
    """A world-frame vector in the body frame (the inverse rotation: the conjugate)."""
    conjugate = np.array([wxyz[0], -wxyz[1], -wxyz[2], -wxyz[3]], dtype=float)
    return rotate_body_to_world(conjugate, np.asarray(v, dtype=float))
