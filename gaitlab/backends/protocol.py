"""gaitlab's serial wire protocol, as pure code: no I/O, no threads, no pyserial.

The protocol itself (framing, every message, the firmware state machine) is specified in
``serial_protocol.md`` next to this module; this module is its reference implementation and
the single place where joint angles are scaled to wire integers (and NaN/inf are refused).

A frame on the wire is ``0x00 | COBS(body) | 0x00`` with
``body = type:u8 | seq:u16 | payload | crc:u16``, all little-endian, the CRC being
CRC-16/CCITT-FALSE over ``type | seq | payload``. Messages are frozen dataclasses holding the
*wire integers* (so a decoded message compares equal to the one that was sent, bit for bit);
``from_radians``-style constructors and ``*_rad`` properties convert to SI units.
"""

from __future__ import annotations

import enum
import math
import struct
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, fields
from typing import ClassVar

import numpy as np

from gaitlab.errors import GaitlabError

__all__ = [
    "ANGLE_LSB",
    "ANGLE_NOT_AVAILABLE",
    "FRAME_OVERHEAD",
    "MAX_ANGLE",
    "MESSAGE_TYPES",
    "NUM_JOINTS",
    "PROTOCOL_VERSION",
    "Ack",
    "Arm",
    "Capability",
    "ClearEstop",
    "Configure",
    "DecoderStats",
    "Direction",
    "Disarm",
    "ErrorCode",
    "Estop",
    "Fault",
    "Frame",
    "FrameDecoder",
    "Heartbeat",
    "HeartbeatReply",
    "Hello",
    "HelloReply",
    "Message",
    "ProtocolError",
    "SetLimits",
    "SetRest",
    "State",
    "Targets",
    "Telemetry",
    "TelemetryFlag",
    "cobs_decode",
    "cobs_encode",
    "crc16_ccitt_false",
    "decode_angles",
    "decode_frame_body",
    "encode_angles",
    "encode_frame",
    "fault_names",
    "message_table_markdown",
]

PROTOCOL_VERSION = 1
"""The protocol version this module speaks; the handshake refuses any other."""

NUM_JOINTS = 12
"""Joints per TARGETS / TELEMETRY message: 4 legs x 3, in gaitlab leg order (RF, LF, RH, LH)."""

ANGLE_LSB = 2e-4
"""One count of a wire angle [rad]: int16 x 2e-4 rad covers +-6.5534 rad (more than a full
turn each way) with a resolution of 0.2 mrad (0.0115 deg), finer than a 12-bit encoder."""

ANGLE_NOT_AVAILABLE = -32768
"""The int16 value of a measured angle the firmware cannot read (decoded as NaN). Never valid in
a target."""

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

HEADER = struct.Struct("<BH")
"""type:u8, seq:u16."""

CRC = struct.Struct("<H")

FRAME_OVERHEAD = 8
"""Wire bytes of a frame beyond its payload: two 0x00 delimiters, one COBS code byte (bodies are
shorter than 254 bytes), type, seq (2) and CRC (2)."""

MAX_ENCODED_FRAME = 256
"""A delimited chunk longer than this [bytes] cannot be a frame: it is dropped as a framing
error (the longest frame of this version is 78 bytes)."""


class ProtocolError(GaitlabError):
    """A value cannot be put on the wire (NaN, out of range) or bytes are not a valid frame."""


class Direction(str, enum.Enum):
    """Who sends a message."""

    HOST_TO_MCU = "host->mcu"
    MCU_TO_HOST = "mcu->host"


class State(enum.IntEnum):
    """The firmware state machine (see serial_protocol.md, "State machine")."""

    BOOT = 0
    IDLE = 1
    ARMED = 2
    HOLD = 3
    LIMP = 4
    ESTOP = 5
    FAULT = 6


class Fault(enum.IntFlag):
    """TELEMETRY fault/warning bits. Events are reported once, in the next telemetry frame;
    conditions are reported while they last."""

    TARGET_CLAMPED = 1 << 0
    """Event: a target was outside the configured joint limits and was clamped."""
    SPEED_LIMITED = 1 << 1
    """Event: a target jumped faster than the configured speed limit allows."""
    RX_ERROR = 1 << 2
    """Event: a frame from the host was rejected (CRC, framing, size)."""
    LOW_BATTERY = 1 << 3
    """Condition: battery voltage below the firmware's threshold (warning)."""
    OVER_TEMPERATURE = 1 << 4
    """Condition: a servo is too hot (enters FAULT)."""
    SERVO_ERROR = 1 << 5
    """Condition: a servo does not answer or reports an error (enters FAULT)."""
    IMU_ERROR = 1 << 6
    """Condition: the IMU does not answer (warning; IMU_VALID is cleared)."""
    WATCHDOG = 1 << 7
    """Event: the command watchdog fired (ARMED -> HOLD or HOLD -> LIMP)."""


FAULT_STATE_CAUSES = Fault.OVER_TEMPERATURE | Fault.SERVO_ERROR
"""Conditions that put the firmware into FAULT."""


class TelemetryFlag(enum.IntFlag):
    """TELEMETRY ``flags`` bits."""

    TORQUE_ON = 1 << 0
    """The servos are driven (ARMED, HOLD, or parking)."""
    IMU_VALID = 1 << 1
    """The IMU fields hold a measurement."""
    BATTERY_VALID = 1 << 2
    """``battery_mv`` holds a measurement."""
    LIMITS_SET = 1 << 3
    """SET_LIMITS was accepted since boot (ARM needs it)."""
    REST_SET = 1 << 4
    """SET_REST was accepted since boot (parking goes there)."""
    Q_ESTIMATED = 1 << 5
    """The servos have no position feedback: ``q`` is the firmware's setpoint, not measured."""


class Capability(enum.IntFlag):
    """HELLO_REPLY ``capabilities`` bits."""

    IMU = 1 << 0
    BATTERY = 1 << 1
    POSITION_FEEDBACK = 1 << 2


class ErrorCode(enum.IntEnum):
    """ACK ``code`` values."""

    OK = 0
    UNKNOWN_TYPE = 1
    BAD_LENGTH = 2
    NO_HANDSHAKE = 3
    BAD_STATE = 4
    ESTOP_LATCHED = 5
    FAULT_ACTIVE = 6
    NOT_CONFIGURED = 7
    INVALID_VALUE = 8
    VERSION_MISMATCH = 9


def fault_names(faults: int) -> tuple[str, ...]:
    """Lower-case names of the set bits of a TELEMETRY ``faults`` field ("unknown_bit9", ...)."""
    names = []
    for bit in range(16):
        if faults & (1 << bit):
            try:
                names.append(str(Fault(1 << bit).name).lower())
            except ValueError:
                names.append(f"unknown_bit{bit}")
    return tuple(names)


# ---------------------------------------------------------------------------- CRC and COBS


def _crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return tuple(table)


_CRC_TABLE = _crc_table()


def crc16_ccitt_false(data: bytes | bytearray | memoryview, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no final xor.

    ``crc16_ccitt_false(b"123456789") == 0x29B1``.
    """
    table = _CRC_TABLE
    for byte in bytes(data):
        crc = ((crc << 8) & 0xFFFF) ^ table[(crc >> 8) ^ byte]
    return crc


def cobs_encode(data: bytes | bytearray) -> bytes:
    """Consistent Overhead Byte Stuffing: the result contains no 0x00 byte.

    Output length is ``len(data) + 1 + len(data) // 254``.
    """
    out = bytearray()
    for block in bytes(data).split(b"\x00"):
        while len(block) >= 254:
            out.append(0xFF)
            out += block[:254]
            block = block[254:]
        out.append(len(block) + 1)
        out += block
    return bytes(out)


def cobs_decode(data: bytes | bytearray) -> bytes:
    """Inverse of :func:`cobs_encode`.

    Raises:
        ProtocolError: a 0x00 byte inside, or a code byte pointing past the end.
    """
    data = bytes(data)
    if not data:
        raise ProtocolError("COBS: empty block")
    if 0 in data:
        raise ProtocolError("COBS: 0x00 inside an encoded block")
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        code = data[i]
        end = i + code
        if end > n:
            raise ProtocolError("COBS: code byte points past the end of the block")
        out += data[i + 1 : end]
        if code != 0xFF and end < n:
            out.append(0)
        i = end
    return bytes(out)


# ---------------------------------------------------------------------------- angles


def encode_angles(q: Iterable[float] | np.ndarray) -> tuple[int, ...]:
    """Joint angles [rad] -> wire int16 counts of :data:`ANGLE_LSB` (round to nearest).

    This is the only place angles are scaled for the wire.

    Raises:
        ProtocolError: a NaN/inf value, or a magnitude above :data:`MAX_ANGLE`.
    """
    values = np.asarray(q, dtype=float).ravel()
    if not np.all(np.isfinite(values)):
        bad = [i for i, v in enumerate(values) if not math.isfinite(v)]
        raise ProtocolError(f"angle: NaN or infinite value at index {bad[0]} is never sent")
    counts = np.rint(values / ANGLE_LSB)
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


def _encode_speeds(speeds: Iterable[float] | np.ndarray) -> tuple[int, ...]:
    values = np.asarray(speeds, dtype=float).ravel()
    if not np.all(np.isfinite(values)) or np.any(values <= 0):
        raise ProtocolError("speed limit: every value must be positive and finite")
    counts = np.rint(values / SPEED_LSB)
    return tuple(int(c) for c in np.clip(counts, 1, 0xFFFF))


# ---------------------------------------------------------------------------- messages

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
            ProtocolError: wrong length or a field value the protocol does not define.
        """
        if len(payload) != cls._STRUCT.size:
            raise ProtocolError(
                f"{cls.NAME}: payload of {len(payload)} bytes, expected {cls._STRUCT.size}"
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
        return cls(**kwargs)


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
            max_speed=_twelve(_encode_speeds(max_speed)),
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
    """Answer to every host message except HELLO, HEARTBEAT and TARGETS."""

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


# ---------------------------------------------------------------------------- frames


def encode_frame(msg: Message, seq: int) -> bytes:
    """The wire bytes of one frame: ``0x00 | COBS(type | seq | payload | crc) | 0x00``."""
    if not 0 <= seq <= 0xFFFF:
        raise ProtocolError(f"sequence number {seq} outside [0, 65535]")
    body = HEADER.pack(msg.TYPE, seq) + msg.pack()
    body += CRC.pack(crc16_ccitt_false(body))
    return b"\x00" + cobs_encode(body) + b"\x00"


def decode_frame_body(encoded: bytes) -> tuple[int, Message]:
    """Decode the bytes between two delimiters into (seq, message).

    Raises:
        ProtocolError: with ``kind`` attribute "framing", "crc" or "malformed".
    """
    try:
        body = cobs_decode(encoded)
    except ProtocolError as exc:
        raise _kind(exc, "framing") from None
    if len(body) < HEADER.size + CRC.size:
        raise _kind(ProtocolError(f"frame of {len(body)} bytes is too short"), "framing")
    (crc,) = CRC.unpack_from(body, len(body) - CRC.size)
    if crc16_ccitt_false(body[: -CRC.size]) != crc:
        raise _kind(ProtocolError("CRC mismatch"), "crc")
    type_id, seq = HEADER.unpack_from(body)
    cls = MESSAGE_TYPES.get(type_id)
    if cls is None:
        error = ProtocolError(f"unknown message type 0x{type_id:02X}")
        raise _kind(error, "malformed", type_id, seq)
    try:
        msg = cls.unpack(body[HEADER.size : -CRC.size])
    except ProtocolError as exc:
        raise _kind(exc, "malformed", type_id, seq) from None
    return seq, msg


def _kind(
    exc: ProtocolError, kind: str, type_id: int | None = None, seq: int | None = None
) -> ProtocolError:
    """Tag a decoding error with its kind (and, past the CRC, the frame's type and seq)."""
    exc.kind = kind  # type: ignore[attr-defined]
    exc.type_id = type_id  # type: ignore[attr-defined]
    exc.seq = seq  # type: ignore[attr-defined]
    return exc


@dataclass(frozen=True)
class Frame:
    """A decoded frame."""

    seq: int
    """Its sequence number."""
    message: Message
    gap: int = 0
    """Frames missing (by sequence number) just before this one."""
    late: bool = False
    """The sequence number went backwards (reordering, or the sender restarted)."""


@dataclass(frozen=True)
class DecoderStats:
    """What a :class:`FrameDecoder` has seen."""

    frames_ok: int = 0
    """Frames delivered."""
    crc_errors: int = 0
    """Frames rejected by the CRC."""
    framing_errors: int = 0
    """Chunks that were no COBS frame (bad code byte, too short, too long)."""
    malformed: int = 0
    """Frames with a good CRC but an unknown type, a wrong size or an undefined value."""
    dropped: int = 0
    """Frames missing according to the sequence numbers (includes rejected ones)."""
    late: int = 0
    """Frames whose sequence number went backwards."""
    duplicates: int = 0
    """Frames that repeated the previous sequence number."""
    bytes_in: int = 0
    """Bytes fed."""

    @property
    def rejected(self) -> int:
        return self.crc_errors + self.framing_errors + self.malformed


class FrameDecoder:
    """Turns a byte stream, in chunks of any size, into frames; never returns a corrupt one.

    Bytes before the first 0x00 are skipped (the stream may start mid-frame). A chunk between
    two delimiters that fails COBS, the CRC, the type table or the payload size is counted and
    dropped; decoding resumes at the next delimiter.

    Args:
        max_frame: longest chunk between delimiters [bytes] considered a frame.
        on_malformed: called with (type id, seq, reason) for a frame whose CRC is good but whose
            type is unknown or whose payload is malformed (a firmware answers those with an ACK
            error code).
    """

    def __init__(
        self,
        *,
        max_frame: int = MAX_ENCODED_FRAME,
        on_malformed: Callable[[int, int, str], None] | None = None,
    ) -> None:
        self._max = int(max_frame)
        self._on_malformed = on_malformed
        self._buf = bytearray()
        self._synced = False
        self._discarding = False
        self._last_seq: int | None = None
        self._counts = dict.fromkeys(
            (
                "frames_ok",
                "crc_errors",
                "framing_errors",
                "malformed",
                "dropped",
                "late",
                "duplicates",
                "bytes_in",
            ),
            0,
        )

    @property
    def stats(self) -> DecoderStats:
        return DecoderStats(**self._counts)

    def reset_sequence(self) -> None:
        """Forget the last sequence number (a new session: the sender may restart at 0)."""
        self._last_seq = None

    def feed(self, data: bytes | bytearray | memoryview) -> list[Message]:
        """Feed bytes; return the messages completed by them, in order."""
        return [f.message for f in self.feed_frames(data)]

    def feed_frames(self, data: bytes | bytearray | memoryview) -> list[Frame]:
        """Feed bytes; return the frames completed by them, with sequence information."""
        data = bytes(data)
        self._counts["bytes_in"] += len(data)
        out: list[Frame] = []
        parts = data.split(b"\x00")
        for i, part in enumerate(parts):
            if i > 0:  # a delimiter precedes this part
                if self._synced and not self._discarding and self._buf:
                    self._finish(bytes(self._buf), out)
                self._synced = True
                self._discarding = False
                self._buf.clear()
            if not self._synced or self._discarding:
                continue
            self._buf += part
            if len(self._buf) > self._max:
                self._counts["framing_errors"] += 1
                self._discarding = True
                self._buf.clear()
        return out

    def _finish(self, encoded: bytes, out: list[Frame]) -> None:
        try:
            seq, msg = decode_frame_body(encoded)
        except ProtocolError as exc:
            kind = getattr(exc, "kind", "framing")
            key = {"crc": "crc_errors", "malformed": "malformed"}.get(kind, "framing_errors")
            self._counts[key] += 1
            if kind == "malformed" and self._on_malformed is not None:
                self._on_malformed(exc.type_id, exc.seq, str(exc))  # type: ignore[attr-defined]
            return
        gap, late = 0, False
        if self._last_seq is not None:
            step = (seq - self._last_seq) & 0xFFFF
            if step == 0:
                self._counts["duplicates"] += 1
            elif step < 0x8000:
                gap = step - 1
                self._counts["dropped"] += gap
            else:
                late = True
                self._counts["late"] += 1
        self._last_seq = seq
        self._counts["frames_ok"] += 1
        out.append(Frame(seq=seq, message=msg, gap=gap, late=late))


def _check_dataclass_layouts() -> None:
    """Every LAYOUT entry is a dataclass field (and vice versa), in the same order."""
    for cls in MESSAGE_TYPES.values():
        names = [f.name for f in fields(cls)]
        assert names == [name for name, _, _ in cls.LAYOUT], cls.NAME


_check_dataclass_layouts()
