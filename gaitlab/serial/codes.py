"""The protocol's numbers with names: version, states, fault and flag bits, ACK codes, and why a
received frame was rejected. Pure: no I/O.

Every enum here appears in ``serial_protocol.md``; a test checks the document against them.
"""

from __future__ import annotations

import enum

from gaitlab.errors import GaitlabError

__all__ = [
    "FAULT_STATE_CAUSES",
    "NUM_JOINTS",
    "PROTOCOL_VERSION",
    "Capability",
    "DecodeError",
    "Direction",
    "ErrorCode",
    "Fault",
    "ProtocolError",
    "RejectReason",
    "State",
    "TelemetryFlag",
    "code_name",
    "fault_names",
]

PROTOCOL_VERSION = 1
"""The protocol version this package speaks; the handshake refuses any other."""

NUM_JOINTS = 12
"""Joints per TARGETS / TELEMETRY message: 4 legs x 3, in gaitlab leg order (RF, LF, RH, LH)."""


class ProtocolError(GaitlabError):
    """A value cannot be put on the wire (NaN, out of range) or bytes are not a valid frame."""


class RejectReason(enum.Enum):
    """Why a received chunk is no frame (every one of these counts in ``rx_errors``)."""

    FRAMING = "framing"
    """COBS decoding failed (a code byte points past the end, or an empty chunk body)."""
    OVERSIZE = "oversize"
    """The encoded chunk is longer than 256 bytes."""
    TOO_SHORT = "too short"
    """The decoded body is shorter than 5 bytes (type, seq, CRC)."""
    CRC = "crc"
    """The CRC does not match."""
    UNKNOWN_TYPE = "unknown type"
    """Good CRC, but the type is not in the message table."""
    BAD_LENGTH = "bad length"
    """Good CRC, known type, but the payload has another size than the table's."""
    INVALID_VALUE = "invalid value"
    """Good CRC and size, but a field holds a value the protocol does not define."""

    @property
    def past_crc(self) -> bool:
        """The frame's CRC was good: its type and seq are known (a firmware may answer it)."""
        return self in (
            RejectReason.UNKNOWN_TYPE,
            RejectReason.BAD_LENGTH,
            RejectReason.INVALID_VALUE,
        )


class DecodeError(ProtocolError):
    """Bytes between two delimiters that are no valid frame.

    Args:
        reason: what was wrong.
        message: the human-readable detail.
        type_id, seq: the frame's type and sequence number when its CRC was good, else None.
    """

    def __init__(
        self,
        reason: RejectReason,
        message: str,
        *,
        type_id: int | None = None,
        seq: int | None = None,
    ) -> None:
        super().__init__(message)
        self.reason = reason
        self.type_id = type_id
        self.seq = seq


class Direction(str, enum.Enum):
    """Who sends a message."""

    HOST_TO_MCU = "host->mcu"
    MCU_TO_HOST = "mcu->host"


class State(enum.IntEnum):
    """The firmware state machine (see serial_protocol.md, section 7)."""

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
    """Event: a frame from the host was rejected (any :class:`RejectReason`)."""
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
    """The IMU fields hold a measurement (the host ignores them otherwise)."""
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


def code_name(code: int) -> str:
    """An ACK code's name ("BAD_STATE"), or "error code N" for one this version does not define."""
    try:
        return ErrorCode(code).name
    except ValueError:
        return f"error code {int(code)}"
