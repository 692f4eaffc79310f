"""The wire protocol as pure code: CRC, COBS, messages, frames, and a decoder that never lies."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import gaitlab.serial as p
from gaitlab.errors import GaitlabError


def crc16_bitwise(data: bytes) -> int:
    """Independent CRC-16/CCITT-FALSE: bit by bit from the polynomial, no table."""
    crc = 0xFFFF
    for byte in data:
        for bit in range(7, -1, -1):
            top = ((crc >> 15) & 1) ^ ((byte >> bit) & 1)
            crc = ((crc << 1) & 0xFFFF) ^ (0x1021 if top else 0)
    return crc


# ---------------------------------------------------------------------------- CRC and COBS


def test_crc_check_value():
    assert p.crc16_ccitt_false(b"123456789") == 0x29B1


@given(st.binary(max_size=300))
def test_crc_table_matches_bitwise_definition(data):
    assert p.crc16_ccitt_false(data) == crc16_bitwise(data)


@pytest.mark.parametrize(
    ("raw", "encoded"),
    [
        (b"\x00", b"\x01\x01"),
        (b"\x00\x00", b"\x01\x01\x01"),
        (b"\x11\x22\x00\x33", b"\x03\x11\x22\x02\x33"),
        (b"\x11\x22\x33\x44", b"\x05\x11\x22\x33\x44"),
        (b"\x11\x00\x00\x00", b"\x02\x11\x01\x01\x01"),
    ],
)
def test_cobs_reference_vectors(raw, encoded):
    assert p.cobs_encode(raw) == encoded
    assert p.cobs_decode(encoded) == raw


@given(st.binary(max_size=600))
def test_cobs_round_trip_has_no_zero_and_bounded_length(data):
    encoded = p.cobs_encode(data)
    assert 0 not in encoded
    assert len(data) + 1 <= len(encoded) <= len(data) + 1 + len(data) // 254
    if len(data) < 254:
        assert len(encoded) == len(data) + 1  # every body of this protocol version
    assert p.cobs_decode(encoded) == data


def test_cobs_decoder_accepts_the_short_form_of_a_full_last_block():
    block = bytes(range(1, 255))  # 254 non-zero bytes: some encoders omit the final 0x01
    assert p.cobs_decode(b"\xff" + block) == block
    assert p.cobs_decode(b"\xff" + block + b"\x01") == block


@pytest.mark.parametrize("bad", [b"", b"\x05\x11\x22", b"\x02\x00", b"\x03\x11"])
def test_cobs_decode_rejects_invalid_blocks(bad):
    with pytest.raises(p.ProtocolError):
        p.cobs_decode(bad)


# ---------------------------------------------------------------------------- angles


@given(st.lists(st.floats(-p.MAX_ANGLE, p.MAX_ANGLE), min_size=12, max_size=12))
def test_angles_round_trip_within_half_a_count(values):
    decoded = p.decode_angles(p.encode_angles(values))
    assert np.all(np.abs(decoded - np.array(values)) <= p.ANGLE_LSB / 2 + 1e-12)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_angles_are_never_encoded(bad):
    q = [0.1] * 12
    q[5] = bad
    with pytest.raises(p.ProtocolError, match="index 5"):
        p.encode_angles(q)
    with pytest.raises(p.ProtocolError):
        p.Targets.from_radians(q)
    assert issubclass(p.ProtocolError, GaitlabError)


@pytest.mark.parametrize(
    ("radians", "counts"),
    [
        (0.0001, 1),  # 0.5 counts: half to even would give 0
        (-0.0001, -1),
        (0.0005, 3),  # 2.5 counts: half to even would give 2
        (-0.0005, -3),
        (0.7227, 3614),  # the TARGETS example of the document: ties either way
        (-1.4455, -7228),
        (0.00029999, 1),
    ],
)
def test_angles_round_half_away_from_zero_like_c_lround(radians, counts):
    """Decision 1: counts = sign(v) * floor(|v| / 2e-4 + 0.5), in double precision."""
    assert p.encode_angles([radians]) == (counts,)
    expected = math.copysign(math.floor(abs(radians) / 2e-4 + 0.5), radians)
    assert counts == expected


def test_out_of_range_angle_is_refused_not_wrapped():
    with pytest.raises(p.ProtocolError, match="wire range"):
        p.encode_angles([7.0] + [0.0] * 11)


def test_not_available_marker_decodes_to_nan_and_is_no_target():
    assert math.isnan(p.decode_angles([p.ANGLE_NOT_AVAILABLE])[0])
    with pytest.raises(p.ProtocolError):
        p.Targets(q=(p.ANGLE_NOT_AVAILABLE,) + (0,) * 11)


# ---------------------------------------------------------------------------- messages

_RANGES = {
    "B": (0, 255),
    "H": (0, 65535),
    "I": (0, 2**32 - 1),
    "h": (-32767, 32767),  # -32768 is "not available", refused in targets
}


@st.composite
def messages(draw, cls=None):
    if cls is None:
        cls = draw(st.sampled_from(sorted(p.MESSAGE_TYPES.values(), key=lambda c: c.TYPE)))
    kwargs = {}
    for name, code, count in cls.LAYOUT:
        lo, hi = _RANGES[code]
        if cls is p.Telemetry and name == "state":
            lo, hi = 0, len(p.State) - 1
        values = draw(st.lists(st.integers(lo, hi), min_size=count, max_size=count))
        kwargs[name] = tuple(values) if count > 1 else values[0]
    return cls(**kwargs)


@pytest.mark.parametrize("cls", sorted(p.MESSAGE_TYPES.values(), key=lambda c: c.TYPE))
@settings(max_examples=30)
@given(data=st.data(), seq=st.integers(0, 65535))
def test_every_message_round_trips_through_a_frame(cls, data, seq):
    msg = data.draw(messages(cls))
    frame = p.encode_frame(msg, seq)
    assert len(frame) == cls.payload_size() + p.FRAME_OVERHEAD
    assert frame[0] == 0 and frame[-1] == 0 and 0 not in frame[1:-1]
    decoded = p.FrameDecoder().feed_frames(frame)
    assert [(f.seq, f.message) for f in decoded] == [(seq, msg)]


def test_message_fields_are_range_checked():
    with pytest.raises(p.ProtocolError, match="joint_count"):
        p.Hello(joint_count=300)
    with pytest.raises(p.ProtocolError, match="expected 12"):
        p.Targets(q=(0,) * 11)
    with pytest.raises(p.ProtocolError, match="unknown state"):
        p.Telemetry(state=99)
    with pytest.raises(p.ProtocolError, match="integer"):
        p.Heartbeat(host_time_us=1.5)


def test_physical_unit_helpers():
    limits = p.SetLimits.from_radians([-1.0] * 12, [2.0] * 12, [7.5] * 12)
    assert np.allclose(limits.lower_rad, -1.0) and np.allclose(limits.upper_rad, 2.0)
    assert np.allclose(limits.max_speed_rad_s, 7.5)
    tel = p.Telemetry(flags=int(p.TelemetryFlag.BATTERY_VALID), battery_mv=12345)
    assert tel.battery_voltage == pytest.approx(12.345)
    assert p.Telemetry(battery_mv=12345).battery_voltage is None
    assert p.fault_names(int(p.Fault.TARGET_CLAMPED | p.Fault.WATCHDOG)) == (
        "target_clamped",
        "watchdog",
    )


# ---------------------------------------------------------------------------- decoder


def _frame_with(body_without_crc: bytes, *, crc_delta: int = 0) -> bytes:
    crc = (p.crc16_ccitt_false(body_without_crc) + crc_delta) & 0xFFFF
    return b"\x00" + p.cobs_encode(body_without_crc + struct.pack("<H", crc)) + b"\x00"


def test_bad_crc_is_counted_and_dropped_and_the_next_frame_decodes():
    good = p.encode_frame(p.Arm(), 2)
    bad = _frame_with(p.HEADER.pack(p.Arm.TYPE, 1), crc_delta=1)
    decoder = p.FrameDecoder()
    assert decoder.feed(bad + good) == [p.Arm()]
    assert decoder.stats.crc_errors == 1 and decoder.stats.frames_ok == 1


def test_good_crc_but_wrong_size_type_or_value_is_malformed_with_a_typed_reason():
    seen = []
    decoder = p.FrameDecoder(on_reject=seen.append)
    short_targets = p.HEADER.pack(p.Targets.TYPE, 5) + b"\x01\x02"
    unknown = p.HEADER.pack(0x7E, 6)
    undefined_limit = p.HEADER.pack(p.SetLimits.TYPE, 7) + struct.pack("<36h", *([-32768] * 36))
    stream = _frame_with(short_targets) + _frame_with(unknown) + _frame_with(undefined_limit)
    assert decoder.feed(stream) == []
    assert decoder.stats.malformed == 3
    R = p.RejectReason
    assert [(e.reason, e.type_id, e.seq) for e in seen] == [
        (R.BAD_LENGTH, p.Targets.TYPE, 5),
        (R.UNKNOWN_TYPE, 0x7E, 6),
        (R.INVALID_VALUE, p.SetLimits.TYPE, 7),
    ]
    assert all(e.reason.past_crc for e in seen)


@pytest.mark.parametrize(
    ("chunk", "reason"),
    [
        (p.cobs_encode(b"\x10\x01\x00\xce"), p.RejectReason.TOO_SHORT),  # 4 bytes decoded
        (b"\x05\x11\x22", p.RejectReason.FRAMING),
        (b"\x01" * 300, p.RejectReason.OVERSIZE),
        (p.encode_frame(p.Arm(), 1)[1:-2] + b"\x01", p.RejectReason.CRC),
    ],
)
def test_each_rejection_carries_its_reason_and_counts(chunk, reason):
    seen = []
    decoder = p.FrameDecoder(on_reject=seen.append)
    assert decoder.feed(b"\x00" + chunk + b"\x00") == []
    assert [e.reason for e in seen] == [reason]
    assert decoder.reasons[reason] == 1 and decoder.stats.rejected == 1
    assert not reason.past_crc and seen[0].type_id is None


def test_minimum_length_is_checked_after_cobs_decoding():
    """Decision 7: a 5-byte body is long enough whatever its encoded length."""
    body = p.HEADER.pack(p.Arm.TYPE, 3)
    body += p.CRC.pack(p.crc16_ccitt_false(body))
    assert len(body) == p.MIN_BODY
    assert p.FrameDecoder().feed(b"\x00" + p.cobs_encode(body) + b"\x00") == [p.Arm()]


def test_bytes_before_the_first_delimiter_are_skipped_and_oversize_chunks_dropped():
    decoder = p.FrameDecoder()
    tail_of_a_frame = p.encode_frame(p.Disarm(), 9)[5:]
    assert decoder.feed(tail_of_a_frame) == []
    assert decoder.stats.rejected == 0
    assert decoder.feed(b"\x00" + b"\x55" * 1000 + p.encode_frame(p.Estop(), 1)) == [p.Estop()]
    assert decoder.stats.framing_errors == 1


def test_sequence_gaps_late_and_duplicate_frames_are_counted():
    frames = [p.encode_frame(p.Heartbeat(host_time_us=i), i) for i in range(6)]
    decoder = p.FrameDecoder()
    got = decoder.feed_frames(frames[0] + frames[1] + frames[4] + frames[4] + frames[2])
    assert [f.seq for f in got] == [0, 1, 4, 4, 2]
    assert [f.gap for f in got] == [0, 0, 2, 0, 0]
    assert got[-1].late
    s = decoder.stats
    assert (s.dropped, s.duplicates, s.late) == (2, 1, 1)


def test_sequence_wraps_around_without_gaps():
    decoder = p.FrameDecoder()
    stream = b"".join(p.encode_frame(p.Arm(), s & 0xFFFF) for s in range(65534, 65539))
    assert len(decoder.feed(stream)) == 5
    assert decoder.stats.dropped == 0 and decoder.stats.late == 0


@settings(max_examples=300, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=2000), st.integers(1, 64))
def test_random_bytes_never_crash_and_never_yield_a_message(data, chunk):
    decoder = p.FrameDecoder()
    out = []
    for i in range(0, len(data), chunk):
        out += decoder.feed(data[i : i + chunk])
    assert out == []


@st.composite
def corrupted_streams(draw):
    msgs = draw(st.lists(messages(), min_size=1, max_size=12))
    frames = [p.encode_frame(m, seq) for seq, m in enumerate(msgs)]
    spans, pos = [], 0
    for f in frames:
        spans.append((pos, pos + len(f) - 1))
        pos += len(f)
    stream = b"".join(frames)
    n_ops = draw(st.integers(0, 8))
    ops = {}
    for _ in range(n_ops):
        where = draw(st.integers(0, len(stream) - 1))
        kind = draw(st.sampled_from(["flip", "drop", "insert", "zero"]))
        ops[where] = (kind, draw(st.binary(min_size=1, max_size=20)), draw(st.integers(0, 7)))
    out = bytearray()
    touched = set()
    for i, byte in enumerate(stream):
        op = ops.get(i)
        if op is not None:
            touched.update(k for k, (a, b) in enumerate(spans) if a <= i <= b)
            kind, garbage, bit = op
            if kind == "flip":
                out.append(byte ^ (1 << bit))
            elif kind == "zero":
                out.append(0)
                out.append(byte)
            elif kind == "insert":
                out += garbage
                out.append(byte)
            # "drop": nothing
        else:
            out.append(byte)
    chunk = draw(st.integers(1, 100))
    return msgs, touched, bytes(out), chunk


@settings(max_examples=400, suppress_health_check=[HealthCheck.too_slow])
@given(corrupted_streams())
def test_corrupted_streams_yield_only_sent_frames_and_every_intact_frame(case):
    msgs, touched, stream, chunk = case
    decoder = p.FrameDecoder()
    got = []
    for i in range(0, len(stream), chunk):
        got += decoder.feed_frames(stream[i : i + chunk])
    sent = {(seq, m) for seq, m in enumerate(msgs)}
    received = [(f.seq, f.message) for f in got]
    assert set(received) <= sent  # never a message that was not sent
    intact = {(seq, msgs[seq]) for seq in range(len(msgs)) if seq not in touched}
    assert intact <= set(received)  # resynchronised on every frame that was not hit


@given(st.lists(messages(), min_size=1, max_size=8), st.lists(st.integers(1, 40), max_size=30))
def test_chunking_does_not_matter(msgs, cuts):
    stream = b"".join(p.encode_frame(m, i) for i, m in enumerate(msgs))
    whole = p.FrameDecoder().feed(stream)
    decoder, parts, pos = p.FrameDecoder(), [], 0
    for cut in cuts:
        parts += decoder.feed(stream[pos : pos + cut])
        pos += cut
    parts += decoder.feed(stream[pos:])
    assert whole == parts == msgs


@given(
    st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 0.1),
    st.lists(st.floats(-10, 10), min_size=3, max_size=3),
)
def test_imu_frame_rotations_match_the_rotation_matrix_and_invert(quat, v):
    from gaitlab.serial.units import rotate_body_to_world, rotate_world_to_body

    w, x, y, z = np.asarray(quat) / np.linalg.norm(quat)
    world_from_body = np.array(  # independent: the textbook matrix of a unit quaternion
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
    q, v = np.array([w, x, y, z]), np.asarray(v)
    assert np.allclose(rotate_body_to_world(q, v), world_from_body @ v, atol=1e-9)
    assert np.allclose(rotate_world_to_body(q, rotate_body_to_world(q, v)), v, atol=1e-9)
