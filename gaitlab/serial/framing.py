"""Frames on the wire: ``0x00 | COBS(type:u8 | seq:u16 | payload | crc:u16) | 0x00``.

COBS comes from the maintained ``cobs`` package (a C extension) and CRC-16/CCITT-FALSE from
the standard library's ``binascii.crc_hqx(data, 0xFFFF)``: measured on this machine for a
63-byte TELEMETRY body they are 50-140 times faster than the hand-written loops they replace
(see :func:`gaitlab.serial.bench.bench_framing`). Pure: no I/O, no threads.

:class:`FrameDecoder` turns a byte stream, in chunks of any size, into frames and never returns
a corrupt one; every rejected chunk carries a :class:`~gaitlab.serial.codes.RejectReason`.
"""

from __future__ import annotations

import binascii
import struct
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass

from cobs import cobs

from gaitlab.serial.codes import DecodeError, ProtocolError, RejectReason
from gaitlab.serial.messages import MAX_ENCODED_FRAME, MESSAGE_TYPES, Message

__all__ = [
    "CRC",
    "HEADER",
    "MIN_BODY",
    "DecoderStats",
    "Frame",
    "FrameDecoder",
    "cobs_decode",
    "cobs_encode",
    "crc16_ccitt_false",
    "decode_frame_body",
    "encode_body",
    "encode_frame",
]

HEADER = struct.Struct("<BH")
"""type:u8, seq:u16."""

CRC = struct.Struct("<H")

MIN_BODY = HEADER.size + CRC.size
"""Shortest body after COBS decoding [bytes]: type, seq, CRC (decision 7)."""


def crc16_ccitt_false(data: bytes | bytearray | memoryview, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no final xor.

    ``crc16_ccitt_false(b"123456789") == 0x29B1``.
    """
    return binascii.crc_hqx(bytes(data), crc)


def cobs_encode(data: bytes | bytearray) -> bytes:
    """Consistent Overhead Byte Stuffing: the result contains no 0x00 byte and is at most
    ``len(data) + 1 + len(data) // 254`` long (exactly ``len(data) + 1`` below 254 bytes)."""
    return cobs.encode(bytes(data))


def cobs_decode(data: bytes | bytearray) -> bytes:
    """Inverse of :func:`cobs_encode` (also accepts a full last block without its 0x01).

    Raises:
        DecodeError: ``FRAMING``: empty, a 0x00 byte inside, or a code byte pointing past the end.
    """
    if not data:
        raise DecodeError(RejectReason.FRAMING, "COBS: empty block")
    try:
        return cobs.decode(bytes(data))
    except cobs.DecodeError as exc:
        raise DecodeError(RejectReason.FRAMING, f"COBS: {exc}") from None


def encode_body(type_id: int, seq: int, payload: bytes, *, crc_delta: int = 0) -> bytes:
    """The wire bytes of a frame with any type and payload (tests and the conformance suite
    build invalid frames with it; ``crc_delta`` spoils the CRC on purpose)."""
    body = HEADER.pack(type_id, seq) + payload
    body += CRC.pack((crc16_ccitt_false(body) + crc_delta) & 0xFFFF)
    return b"\x00" + cobs_encode(body) + b"\x00"


def encode_frame(msg: Message, seq: int) -> bytes:
    """The wire bytes of one frame: ``0x00 | COBS(type | seq | payload | crc) | 0x00``."""
    if not 0 <= seq <= 0xFFFF:
        raise ProtocolError(f"sequence number {seq} outside [0, 65535]")
    return encode_body(msg.TYPE, seq, msg.pack())


def decode_frame_body(encoded: bytes, *, check_crc: bool = True) -> tuple[int, Message]:
    """Decode the bytes between two delimiters into (seq, message).

    ``check_crc=False`` is fault injection only (``gaitlab emulate --defect crc``).

    Raises:
        DecodeError: with its reason; past the CRC also the frame's type and seq.
    """
    if len(encoded) > MAX_ENCODED_FRAME:
        raise DecodeError(RejectReason.OVERSIZE, f"chunk of {len(encoded)} bytes is too long")
    body = cobs_decode(encoded)
    if len(body) < MIN_BODY:
        raise DecodeError(RejectReason.TOO_SHORT, f"frame of {len(body)} bytes is too short")
    (crc,) = CRC.unpack_from(body, len(body) - CRC.size)
    if check_crc and crc16_ccitt_false(body[: -CRC.size]) != crc:
        raise DecodeError(RejectReason.CRC, "CRC mismatch")
    type_id, seq = HEADER.unpack_from(body)
    cls = MESSAGE_TYPES.get(type_id)
    if cls is None:
        raise DecodeError(
            RejectReason.UNKNOWN_TYPE,
            f"unknown message type 0x{type_id:02X}",
            type_id=type_id,
            seq=seq,
        )
    try:
        msg = cls.unpack(body[HEADER.size : -CRC.size])
    except DecodeError as exc:
        raise DecodeError(exc.reason, str(exc), type_id=type_id, seq=seq) from None
    return seq, msg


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
    duplicate: bool = False
    """The sequence number repeated the previous frame's."""


_FRAMING_REASONS = (RejectReason.FRAMING, RejectReason.OVERSIZE, RejectReason.TOO_SHORT)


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
        """Every rejected chunk (what a firmware reports as ``rx_errors``, decision 4)."""
        return self.crc_errors + self.framing_errors + self.malformed


class FrameDecoder:
    """Turns a byte stream, in chunks of any size, into frames; never returns a corrupt one.

    Bytes before the first 0x00 are skipped (the stream may start mid-frame); empty chunks
    between delimiters are ignored. A chunk that fails COBS, the size bounds, the CRC, the type
    table or the payload is counted and dropped; decoding resumes at the next delimiter.

    Args:
        max_frame: longest chunk between delimiters [bytes] considered a frame.
        on_reject: called with the :class:`DecodeError` of every rejected chunk (a firmware
            counts it and answers those past the CRC with an ACK code).
        check_crc: False accepts frames with a bad CRC: fault injection only.
    """

    def __init__(
        self,
        *,
        max_frame: int = MAX_ENCODED_FRAME,
        on_reject: Callable[[DecodeError], None] | None = None,
        check_crc: bool = True,
    ) -> None:
        self._max = int(max_frame)
        self._on_reject = on_reject
        self._check_crc = bool(check_crc)
        self._buf = bytearray()
        self._synced = False
        self._discarding = False
        self._last_seq: int | None = None
        self._counts: Counter[str] = Counter()
        self.reasons: Counter[RejectReason] = Counter()
        """Rejected chunks by reason."""

    @property
    def stats(self) -> DecoderStats:
        return DecoderStats(**self._counts)

    def reset_sequence(self) -> None:
        """Forget the last sequence number (a new session: the sender may restart at 0)."""
        self._last_seq = None

    def discard_partial(self) -> None:
        """Drop a partly received chunk (after discarding input, decision 11): the next bytes
        are decoded only after the next delimiter."""
        self._buf.clear()
        self._synced = False
        self._discarding = False

    def feed(self, data: bytes | bytearray | memoryview) -> list[Message]:
        """Feed bytes; return the messages completed by them, in order."""
        return [f.message for f in self.feed_frames(data)]

    def feed_frames(self, data: bytes | bytearray | memoryview) -> list[Frame]:
        """Feed bytes; return the frames completed by them, with sequence information."""
        data = bytes(data)
        self._counts["bytes_in"] += len(data)
        out: list[Frame] = []
        for i, part in enumerate(data.split(b"\x00")):
            if i > 0:  # a delimiter precedes this part
                if self._synced and not self._discarding and self._buf:
                    self._finish(bytes(self._buf), out)
                self._synced = True
                self._discarding = False
                self._buf.clear()
            if not self._synced or self._discarding:
                continue
            self._buf += part
            if len(self._buf) > self._max:  # dropped as soon as it exceeds the limit
                self._reject(DecodeError(RejectReason.OVERSIZE, "chunk too long"))
                self._discarding = True
                self._buf.clear()
        return out

    def _reject(self, error: DecodeError) -> None:
        reason = error.reason
        self.reasons[reason] += 1
        if reason is RejectReason.CRC:
            self._counts["crc_errors"] += 1
        elif reason in _FRAMING_REASONS:
            self._counts["framing_errors"] += 1
        else:
            self._counts["malformed"] += 1
        if self._on_reject is not None:
            self._on_reject(error)

    def _finish(self, encoded: bytes, out: list[Frame]) -> None:
        try:
            seq, msg = decode_frame_body(encoded, check_crc=self._check_crc)
        except DecodeError as exc:
            self._reject(exc)
            return
        gap, late, duplicate = 0, False, False
        if self._last_seq is not None:
            step = (seq - self._last_seq) & 0xFFFF
            if step == 0:
                duplicate = True
                self._counts["duplicates"] += 1
            elif step < 0x8000:
                gap = step - 1
                self._counts["dropped"] += gap
            else:
                late = True
                self._counts["late"] += 1
        self._last_seq = seq
        self._counts["frames_ok"] += 1
        out.append(Frame(seq=seq, message=msg, gap=gap, late=late, duplicate=duplicate))
