"""Every message of the protocol as a frozen dataclass holding *wire integers*, and the message
table. Pure: no I/O.

A decoded message compares equal to the one that was sent, bit for bit; ``from_radians``-style
constructors and ``*_rad`` properties convert to SI units (through :mod:`gaitlab.serial.units`).
Each class declares ``TYPE``, ``NAME``, ``DIRECTION`` and ``LAYOUT`` (field, struct code, count)
in payload order; the struct, the document's payload column and the size all derive from it.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable
from dataclasses import dataclass, fields
from typing import ClassVar

import numpy as np

from gaitlab.serial.codes import (
    NUM_JOINTS,
    PROTOCOL_VERSION,
    DecodeError,
    Direction,
    ErrorCode,
    ProtocolError,
    RejectReason,
    State,
    TelemetryFlag,
)
from gaitlab.serial.units import (
    ACCEL_LSB,
    ANGLE_NOT_AVAILABLE,
    BATTERY_LSB,
    GYRO_LSB,
    QUAT_LSB,
    SPEED_LSB,
    decode_angles,
    encode_angles,
    encode_speeds,
)

__all__ = [
    "ACKED_TYPES",
    "FRAME_OVERHEAD",
    "MAX_ENCODED_FRAME",
    "MESSAGE_TYPES",
    "UNANSWERED_REJECTS",
    "Ack",
    "Arm",
    "ClearEstop",
    "Configure",
    "Disarm",
    "Estop",
    "Heartbeat",
    "HeartbeatReply",
    "Hello",
    "HelloReply",
    "Message",
    "SetLimits",
    "SetRest",
    "Targets",
    "Telemetry",
    "message_table_markdown",
]

FRAME_OVERHEAD = 8
"""Wire bytes of a frame beyond its payload: two 0x00 delimiters, one COBS code byte (bodies are
shorter than 254 bytes), type, seq (2) and CRC (2)."""

MAX_ENCODED_FRAME = 256
"""A delimited chunk longer than this [bytes] cannot be a frame: it is dropped as oversize (the
longest frame of this version is 80 bytes)."""

_FIELD_SIZES = {"B": 1, "b": 1, "H": 2, "h": 2, "I": 4, "i": 4}
_FIELD_NAMES = {"B": "u8", "b": "i8", "H": "u16", "h": "i16", "I": "u32", "i": "i32"}


@dataclass(frozen=True)
class Message:
    """Base of every message. Subclasses declare ``TYPE``, ``NAME``, ``DIRECTION`` and
    ``LAYOUT`` (field name, struct code, count) in payload order; fields hold wire integers."""

    TYPE: ClassVar[int] = -1
    NAME: ClassVar[str] = ""
    DIRECTION: ClassVar[Direction] = Direction.HOST_TO_MCU
    LAYOUT: ClassVar[tuple[tuple[str, str, int], ...]] = ()
    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<")

    def __init_subclass__(cls) -> None:
        super().__init_subclass__()
        cls._STRUCT = struct.Struct("<" + "".join(f"{n}{c}" for _, c, n in cls.LAYOUT))

    def __post_init__(self) -> None:
        for name, code, count in self.LAYOUT:
            value = getattr(self, name)
            if count > 1:
                if not isinstance(value, tuple):
                    value = tuple(value)
                    object.__setattr__(self, name, value)
                if len(value) != count:
                    raise ProtocolError(f"{self.NAME}.{name}: expected {count} values")
                for v in value:
                    self._check_int(name, code, v)
            else:
                self._check_int(name, code, value)
        self._validate()

    def _check_int(self, name: str, code: str, value: object) -> None:
        if isinstance(value, bool) or not isinstance(value, int | np.integer):
            raise ProtocolError(f"{self.NAME}.{name}: expected an integer, got {value!r}")
        bits = 8 * _FIELD_SIZES[code]
        lo, hi = (0, 2**bits - 1) if code.isupper() else (-(2 ** (bits - 1)), 2 ** (bits - 1) - 1)
        if not lo <= int(value) <= hi:
            raise ProtocolError(f"{self.NAME}.{name}: {value} outside [{lo}, {hi}]")

    def _validate(self) -> None:
        """Message-specific checks (enum values); raise ProtocolError."""

    @classmethod
    def payload_size(cls) -> int:
        """Payload length [bytes]."""
        return cls._STRUCT.size

    @classmethod
    def payload_description(cls) -> str:
        """The payload layout as ``name:u16 q[12]:i16 ...`` (the doc table's payload column)."""
        if not cls.LAYOUT:
            return "-"
        parts = []
        for name, code, count in cls.LAYOUT:
            kind = _FIELD_NAMES[code]
            parts.append(f"{name}[{count}]:{kind}" if count > 1 else f"{name}:{kind}")
        return " ".join(parts)

    def pack(self) -> bytes:
        """The payload bytes."""
        values: list[int] = []
        for name, _, count in self.LAYOUT:
            value = getattr(self, name)
            values.extend(int(v) for v in value) if count > 1 else values.append(int(value))
        return self._STRUCT.pack(*values)

    @classmethod
    def unpack(cls, payload: bytes) -> Message:
        """Parse a payload.

        Raises:
            DecodeError: wrong length (``BAD_LENGTH``) or a field value the protocol does not
                define (``INVALID_VALUE``).
        """
        if len(payload) != cls._STRUCT.size:
            raise DecodeError(
                RejectReason.BAD_LENGTH,
                f"{cls.NAME}: payload of {len(payload)} bytes, expected {cls._STRUCT.size}",
            )
        flat = cls._STRUCT.unpack(payload)
        kwargs: dict[str, object] = {}
        i = 0
        for name, _, count in cls.LAYOUT:
            if count > 1:
                kwargs[name] = tuple(flat[i : i + count])
            else:
                kwargs[name] = flat[i]
            i += count
        try:
            return cls(**kwargs)
        except ProtocolError as exc:
            raise DecodeError(RejectReason.INVALID_VALUE, str(exc)) from None


@dataclass(frozen=True)
class Hello(Message):
    """Host opens a session. Layout frozen across protocol versions."""

    TYPE = 0x01
    NAME = "HELLO"
    LAYOUT = (("version", "H", 1), ("joint_count", "B", 1))

    version: int = PROTOCOL_VERSION
    """Protocol version the host speaks."""
    joint_count: int = NUM_JOINTS
    """Joints the host drives."""


@dataclass(frozen=True)
class Heartbeat(Message):
    """Host liveness and round-trip probe; answered at once with HEARTBEAT_REPLY."""

    TYPE = 0x02
    NAME = "HEARTBEAT"
    LAYOUT = (("host_time_us", "I", 1),)

    host_time_us: int = 0
    """Host clock [us], wrapping at 2^32; echoed back."""


@dataclass(frozen=True)
class Targets(Message):
    """Joint targets, servo angles, in gaitlab joint order. Never acknowledged."""

    TYPE = 0x03
    NAME = "TARGETS"
    LAYOUT = (("q", "h", NUM_JOINTS),)

    q: tuple[int, ...] = (0,) * NUM_JOINTS
    """12 servo angle targets [ANGLE_LSB counts]."""

    def _validate(self) -> None:
        if ANGLE_NOT_AVAILABLE in self.q:
            raise ProtocolError(f"TARGETS: {ANGLE_NOT_AVAILABLE} (not available) is no target")

    @classmethod
    def from_radians(cls, q: Iterable[float] | np.ndarray) -> Targets:
        """From 12 servo angles [rad] (NaN/inf/out of range raise ProtocolError)."""
        return cls(q=_twelve(encode_angles(q)))

    @property
    def q_rad(self) -> np.ndarray:
        """(12,) targets [rad]."""
        return decode_angles(self.q)


def _twelve(values: tuple[int, ...]) -> tuple[int, ...]:
    if len(values) != NUM_JOINTS:
        raise ProtocolError(f"expected {NUM_JOINTS} joint values, got {len(values)}")
    return values


@dataclass(frozen=True)
class Arm(Message):
    """Start executing targets, from the measured pose."""

    TYPE = 0x10
    NAME = "ARM"


@dataclass(frozen=True)
class Disarm(Message):
    """Stop executing targets: park slowly at the rest pose, then remove torque (IDLE)."""

    TYPE = 0x11
    NAME = "DISARM"


@dataclass(frozen=True)
class Estop(Message):
    """Emergency stop: remove torque now, latch ESTOP until CLEAR."""

    TYPE = 0x12
    NAME = "ESTOP"


@dataclass(frozen=True)
class ClearEstop(Message):
    """Clear a latched ESTOP (or a FAULT whose cause is gone): -> IDLE, disarmed."""

    TYPE = 0x13
    NAME = "CLEAR"


@dataclass(frozen=True)
class Configure(Message):
    """Watchdog timing, telemetry rate, parking speed."""

    TYPE = 0x20
    NAME = "CONFIGURE"
    LAYOUT = (
        ("hold_timeout_ms", "H", 1),
        ("limp_timeout_ms", "H", 1),
        ("telemetry_rate_hz", "H", 1),
        ("park_speed_mrad_s", "H", 1),
        ("park_timeout_ms", "H", 1),
    )

    hold_timeout_ms: int = 100
    """ARMED without a TARGETS frame for this long -> HOLD [ms] (10..1000)."""
    limp_timeout_ms: int = 1000
    """HOLD for this long -> LIMP [ms] (0..10000)."""
    telemetry_rate_hz: int = 300
    """TELEMETRY frames per second (1..1000)."""
    park_speed_mrad_s: int = 500
    """Joint speed while parking at the rest pose [mrad/s]; 0 = remove torque at once."""
    park_timeout_ms: int = 3000
    """Parking gives up and removes torque after this long [ms]."""


@dataclass(frozen=True)
class SetLimits(Message):
    """Joint limits (servo angles) and speed limits; ARM is refused until these are set."""

    TYPE = 0x21
    NAME = "SET_LIMITS"
    LAYOUT = (
        ("lower", "h", NUM_JOINTS),
        ("upper", "h", NUM_JOINTS),
        ("max_speed", "H", NUM_JOINTS),
    )

    lower: tuple[int, ...] = (0,) * NUM_JOINTS
    """12 lower servo angle limits [ANGLE_LSB counts]."""
    upper: tuple[int, ...] = (0,) * NUM_JOINTS
    """12 upper servo angle limits [ANGLE_LSB counts]."""
    max_speed: tuple[int, ...] = (1,) * NUM_JOINTS
    """12 speed limits [mrad/s]."""

    def _validate(self) -> None:
        if ANGLE_NOT_AVAILABLE in self.lower or ANGLE_NOT_AVAILABLE in self.upper:
            raise ProtocolError("SET_LIMITS: -32768 (not available) is no limit")

    @classmethod
    def from_radians(
        cls,
        lower: Iterable[float] | np.ndarray,
        upper: Iterable[float] | np.ndarray,
        max_speed: Iterable[float] | np.ndarray,
    ) -> SetLimits:
        """From servo-angle limits [rad] and speed limits [rad/s], 12 each."""
        return cls(
            lower=_twelve(encode_angles(lower)),
            upper=_twelve(encode_angles(upper)),
            max_speed=_twelve(encode_speeds(max_speed)),
        )

    @property
    def lower_rad(self) -> np.ndarray:
        return decode_angles(self.lower)

    @property
    def upper_rad(self) -> np.ndarray:
        return decode_angles(self.upper)

    @property
    def max_speed_rad_s(self) -> np.ndarray:
        return np.asarray(self.max_speed, dtype=float) * SPEED_LSB


@dataclass(frozen=True)
class SetRest(Message):
    """The rest pose (servo angles) that parking moves to."""

    TYPE = 0x22
    NAME = "SET_REST"
    LAYOUT = (("q", "h", NUM_JOINTS),)

    q: tuple[int, ...] = (0,) * NUM_JOINTS
    """12 servo angles [ANGLE_LSB counts]."""

    def _validate(self) -> None:
        if ANGLE_NOT_AVAILABLE in self.q:
            raise ProtocolError("SET_REST: -32768 (not available) is no pose")

    @classmethod
    def from_radians(cls, q: Iterable[float] | np.ndarray) -> SetRest:
        return cls(q=_twelve(encode_angles(q)))


@dataclass(frozen=True)
class HelloReply(Message):
    """Firmware answers HELLO (always, whatever the version). Layout frozen across versions."""

    TYPE = 0x81
    NAME = "HELLO_REPLY"
    DIRECTION = Direction.MCU_TO_HOST
    LAYOUT = (
        ("version", "H", 1),
        ("joint_count", "B", 1),
        ("capabilities", "B", 1),
        ("firmware_major", "B", 1),
        ("firmware_minor", "B", 1),
        ("state", "B", 1),
    )

    version: int = PROTOCOL_VERSION
    """Protocol version the firmware speaks."""
    joint_count: int = NUM_JOINTS
    """Joints the firmware drives."""
    capabilities: int = 0
    """:class:`Capability` bits."""
    firmware_major: int = 0
    firmware_minor: int = 0
    state: int = State.IDLE
    """:class:`State` after handling the HELLO."""


@dataclass(frozen=True)
class HeartbeatReply(Message):
    """Answer to HEARTBEAT, sent at once: the host's time echoed, and the firmware clock."""

    TYPE = 0x82
    NAME = "HEARTBEAT_REPLY"
    DIRECTION = Direction.MCU_TO_HOST
    LAYOUT = (("host_time_us", "I", 1), ("mcu_time_us", "I", 1))

    host_time_us: int = 0
    mcu_time_us: int = 0


@dataclass(frozen=True)
class Telemetry(Message):
    """Measured state, streamed at the configured rate after a successful HELLO."""

    TYPE = 0x83
    NAME = "TELEMETRY"
    DIRECTION = Direction.MCU_TO_HOST
    LAYOUT = (
        ("state", "B", 1),
        ("flags", "B", 1),
        ("faults", "H", 1),
        ("last_target_seq", "H", 1),
        ("mcu_time_us", "I", 1),
        ("battery_mv", "H", 1),
        ("rx_errors", "H", 1),
        ("q", "h", NUM_JOINTS),
        ("imu_quat", "h", 4),
        ("imu_gyro", "h", 3),
        ("imu_accel", "h", 3),
    )

    state: int = State.IDLE
    """:class:`State`."""
    flags: int = 0
    """:class:`TelemetryFlag` bits."""
    faults: int = 0
    """:class:`Fault` bits."""
    last_target_seq: int = 0
    """Sequence number of the last TARGETS frame applied."""
    mcu_time_us: int = 0
    """Firmware clock at the measurement [us], wrapping at 2^32."""
    battery_mv: int = 0
    """Battery voltage [mV] (valid if BATTERY_VALID)."""
    rx_errors: int = 0
    """Frames from the host the firmware rejected since boot (wraps at 2^16)."""
    q: tuple[int, ...] = (0,) * NUM_JOINTS
    """12 measured servo angles [ANGLE_LSB counts]; -32768 = not available."""
    imu_quat: tuple[int, ...] = (16384, 0, 0, 0)
    """Orientation w, x, y, z, world from body [1/16384]."""
    imu_gyro: tuple[int, ...] = (0, 0, 0)
    """Angular rate in the body frame [mrad/s]."""
    imu_accel: tuple[int, ...] = (0, 0, 0)
    """Specific force in the body frame [2e-3 m/s^2]."""

    def _validate(self) -> None:
        try:
            State(self.state)
        except ValueError:
            raise ProtocolError(f"TELEMETRY: unknown state {self.state}") from None

    @property
    def q_rad(self) -> np.ndarray:
        """(12,) measured servo angles [rad], NaN where not available."""
        return decode_angles(self.q)

    @property
    def battery_voltage(self) -> float | None:
        """Battery voltage [V], or None if not measured."""
        if not self.flags & TelemetryFlag.BATTERY_VALID:
            return None
        return self.battery_mv * BATTERY_LSB

    @property
    def imu_valid(self) -> bool:
        return bool(self.flags & TelemetryFlag.IMU_VALID)

    @property
    def orientation_wxyz(self) -> np.ndarray:
        """(4,) unit quaternion w, x, y, z (world from body)."""
        quat = np.asarray(self.imu_quat, dtype=float) * QUAT_LSB
        norm = float(np.linalg.norm(quat))
        return quat / norm if norm > 0 else np.array([1.0, 0.0, 0.0, 0.0])

    @property
    def gyro_rad_s(self) -> np.ndarray:
        """(3,) angular rate, body frame [rad/s]."""
        return np.asarray(self.imu_gyro, dtype=float) * GYRO_LSB

    @property
    def accel_m_s2(self) -> np.ndarray:
        """(3,) specific force, body frame [m/s^2]."""
        return np.asarray(self.imu_accel, dtype=float) * ACCEL_LSB


@dataclass(frozen=True)
class Ack(Message):
    """Answer to every host message except HELLO, HEARTBEAT and TARGETS (also to a rejected
    frame with a good CRC, except those three types)."""

    TYPE = 0x84
    NAME = "ACK"
    DIRECTION = Direction.MCU_TO_HOST
    LAYOUT = (("acked_type", "B", 1), ("acked_seq", "H", 1), ("code", "B", 1))

    acked_type: int = 0
    """Type of the message answered."""
    acked_seq: int = 0
    """Sequence number of the frame answered."""
    code: int = ErrorCode.OK
    """:class:`ErrorCode`."""

    @property
    def error(self) -> ErrorCode | int:
        try:
            return ErrorCode(self.code)
        except ValueError:
            return self.code


MESSAGE_TYPES: dict[int, type[Message]] = {
    cls.TYPE: cls
    for cls in (
        Hello,
        Heartbeat,
        Targets,
        Arm,
        Disarm,
        Estop,
        ClearEstop,
        Configure,
        SetLimits,
        SetRest,
        HelloReply,
        HeartbeatReply,
        Telemetry,
        Ack,
    )
}
"""Type id -> message class, for every message of this protocol version."""

ACKED_TYPES = frozenset(
    t
    for t, cls in MESSAGE_TYPES.items()
    if cls.DIRECTION is Direction.HOST_TO_MCU and cls not in (Hello, Heartbeat, Targets)
)
"""Host messages the firmware answers with an ACK."""

UNANSWERED_REJECTS = frozenset((Hello.TYPE, Heartbeat.TYPE, Targets.TYPE))
"""Types whose rejected frames (bad size, undefined value) are never answered, only counted
(decision 3): a HELLO is answered only by HELLO_REPLY, a HEARTBEAT only by HEARTBEAT_REPLY, a
TARGETS frame never."""

for _cls in MESSAGE_TYPES.values():
    assert _cls.payload_size() + FRAME_OVERHEAD <= MAX_ENCODED_FRAME


def message_table_markdown() -> str:
    """The message table of serial_protocol.md, generated from the code."""
    lines = [
        "| id | name | direction | payload | bytes | wire |",
        "|----|------|-----------|---------|-------|------|",
    ]
    for t, cls in sorted(MESSAGE_TYPES.items()):
        size = cls.payload_size()
        lines.append(
            f"| 0x{t:02X} | {cls.NAME} | {cls.DIRECTION.value} | {cls.payload_description()} "
            f"| {size} | {size + FRAME_OVERHEAD} |"
        )
    return "\n".join(lines)


def _check_dataclass_layouts() -> None:
    """Every LAYOUT entry is a dataclass field (and vice versa), in the same order."""
    for cls in MESSAGE_TYPES.values():
        names = [f.name for f in fields(cls)]
        assert names == [name for name, _, _ in cls.LAYOUT], cls.NAME


_check_dataclass_layouts()
