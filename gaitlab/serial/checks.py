"""The rules of ``gaitlab check-device``, one function each, and the state they share.

See :mod:`gaitlab.serial.conformance` for what the suite sends and why it is safe. A rule
returns the measured figure or raises :class:`CheckFailed` with it.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from gaitlab.errors import GaitlabError
from gaitlab.serial import messages as m
from gaitlab.serial.codes import NUM_JOINTS, ErrorCode, Fault, State, TelemetryFlag, code_name
from gaitlab.serial.framing import encode_body
from gaitlab.serial.probe import Probe
from gaitlab.serial.units import ANGLE_LSB

__all__ = ["LINK_ALLOWANCE", "RULES", "CheckFailed", "Suite"]

HOLD_MS, LIMP_MS = 100, 1000
"""The watchdog timing the suite configures [ms] (the protocol's defaults)."""

LINK_ALLOWANCE = 0.02
"""Default transport and scheduling slack [s] of the timing rules, on top of the protocol's
(and the telemetry rate's tolerance of 10 % grows by this fraction)."""

STREAM_PERIOD = 0.01
"""The suite streams TARGETS every 10 ms."""

LIMIT_HALF_WIDTH = 500
"""Limits around the measured pose, each side [counts] (0.1 rad)."""

CLAMP_OFFSET = 1500
"""Joint 0's target below its lower limit [counts] (0.3 rad): clamped back to the pose."""

MOTION_STEP = 0.05
"""Largest move of ``allow_motion`` [rad], one joint at a time."""

MOTION_SPEED = 0.25
"""Speed of those moves [rad/s]."""


class CheckFailed(GaitlabError):
    """A rule's expectation did not hold: the message is the measured figure."""


class Suite:
    """The state the rules share: the probe, the pose, the limits."""

    def __init__(
        self, probe: Probe, *, allow_motion: bool, telemetry_rate: int, slack: float
    ) -> None:
        self.probe = probe
        self.slack = slack
        """Transport and scheduling allowance [s] of the timing rules."""
        self.allow_motion = allow_motion
        self.rate = telemetry_rate
        self.period = 1.0 / telemetry_rate
        self.q0: tuple[int, ...] = (0,) * NUM_JOINTS
        self.handshake_ok = False
        self.streams: list[tuple[float, float]] = []
        """(start, end) of every streaming interval, for the telemetry rate."""

    # -- helpers -----------------------------------------------------------------------------

    def need(self, condition: bool, figure: str) -> None:
        if not condition:
            raise CheckFailed(figure)

    def ack(self, msg: m.Message, expected: ErrorCode = ErrorCode.OK) -> None:
        code = self.probe.request(msg)
        got = "no ACK" if code is None else code_name(code)
        self.need(code == expected, f"{msg.NAME}: {got} (expected {expected.name})")

    def telemetry(self, timeout: float = 0.5) -> m.Telemetry:
        tel = self.probe.telemetry(timeout)
        self.need(tel is not None, f"no TELEMETRY within {timeout * 1000:.0f} ms")
        assert tel is not None
        return tel

    def settled_telemetry(self) -> m.Telemetry:
        """A TELEMETRY frame built after everything sent so far was handled (a HEARTBEAT's
        reply marks the point: the ordering rule of section 5)."""
        probe = self.probe
        got = None
        for _ in range(3):  # a device that dropped its backlog (decision 11) answers the next
            since = probe.mark()
            stamp = int(time.monotonic() * 1e6) & 0xFFFFFFFF
            probe.send(m.Heartbeat(host_time_us=stamp))
            got = probe.wait_for(
                lambda r, st=stamp: isinstance(r, m.HeartbeatReply) and r.host_time_us == st,
                0.3,
                since=since,
            )
            if got is not None:
                break
        self.need(got is not None, "no HEARTBEAT_REPLY: the link did not resynchronise")
        return self.telemetry()

    def events_since(self, since: int) -> Fault:
        """The fault bits of every TELEMETRY received after ``since`` (an event is reported in
        one frame only, which may come before the one :meth:`settled_telemetry` returns)."""
        bits = 0
        for _, frame in self.probe.log[since:]:
            if isinstance(frame.message, m.Telemetry):
                bits |= frame.message.faults
        return Fault(bits)

    def limits(self, *, speed_counts: int = 5000, joint0_speed: int | None = None) -> m.SetLimits:
        lower = [max(-32767, q - LIMIT_HALF_WIDTH) for q in self.q0]
        lower[0] = self.q0[0]
        upper = [min(32767, q + LIMIT_HALF_WIDTH) for q in self.q0]
        speed = [speed_counts] * NUM_JOINTS
        if joint0_speed is not None:
            speed[0] = joint0_speed
        return m.SetLimits(lower=tuple(lower), upper=tuple(upper), max_speed=tuple(speed))

    def clamped_target(self) -> m.Targets:
        q = list(self.q0)
        q[0] = max(-32767, q[0] - CLAMP_OFFSET)
        return m.Targets(q=tuple(q))

    def stream(self, seconds: float, target: Callable[[float], m.Targets] | None = None) -> float:
        """Send TARGETS every 10 ms for ``seconds``; return the time of the last one sent."""
        probe = self.probe
        start = time.monotonic()
        deadline, last = start, start
        while (now := time.monotonic()) - start < seconds:
            probe.send(target(now - start) if target else m.Targets(q=self.q0))
            last = now
            deadline += STREAM_PERIOD
            time.sleep(max(0.0, deadline - time.monotonic()))
        self.streams.append((start, last))
        return last

    def arm(self) -> None:
        self.ack(m.Arm())

    def disarm(self) -> None:
        self.probe.request(m.Disarm())


# ---------------------------------------------------------------------------- the rules


def _version_refusal(s: Suite) -> str:
    probe = s.probe
    since = probe.mark()
    probe.send(m.Hello(version=2))
    got = probe.wait_for(lambda r: isinstance(r, m.HelloReply), 0.5, since=since)
    s.need(got is not None, "no HELLO_REPLY to a HELLO of version 2")
    assert got is not None
    reply = got[1].message
    s.need(reply.version == 1, f"HELLO_REPLY announces version {reply.version}")  # type: ignore[attr-defined]
    s.ack(m.Configure(), ErrorCode.NO_HANDSHAKE)
    stamp = 0x5EED
    since = probe.mark()
    probe.send(m.Heartbeat(host_time_us=stamp))
    time.sleep(max(0.2, 3 * s.period))
    log = probe.log[since:]
    s.need(not any(isinstance(f.message, m.Telemetry) for _, f in log), "TELEMETRY after it")
    s.need(not any(isinstance(f.message, m.HeartbeatReply) for _, f in log), "HEARTBEAT answered")
    return "HELLO_REPLY v1, commands NO_HANDSHAKE, no telemetry, HEARTBEAT ignored"


def _handshake(s: Suite) -> str:
    probe = s.probe
    since = probe.mark()
    probe.send(m.Hello())
    got = probe.wait_for(lambda r: isinstance(r, m.HelloReply), 0.5, since=since)
    s.need(got is not None, "no HELLO_REPLY")
    assert got is not None
    reply: m.HelloReply = got[1].message  # type: ignore[assignment]
    s.need(
        (reply.version, reply.joint_count) == (1, NUM_JOINTS),
        f"version {reply.version}, {reply.joint_count} joints",
    )
    s.telemetry()
    if s.telemetry().state == State.ESTOP:  # latched by an earlier session
        s.ack(m.ClearEstop())
    s.handshake_ok = True
    state = State(reply.state).name if reply.state in State._value2member_map_ else reply.state
    return (
        f"v{reply.version}, {reply.joint_count} joints, firmware "
        f"{reply.firmware_major}.{reply.firmware_minor}, caps 0x{reply.capabilities:02x}, {state}"
    )


def _configure(s: Suite) -> str:
    s.disarm()
    tel = s.telemetry()
    s.need(m.ANGLE_NOT_AVAILABLE not in tel.q, "a joint's angle is not available")
    s.q0 = tel.q
    s.ack(m.Configure(hold_timeout_ms=5), ErrorCode.INVALID_VALUE)
    s.ack(
        m.Configure(
            hold_timeout_ms=HOLD_MS,
            limp_timeout_ms=LIMP_MS,
            telemetry_rate_hz=s.rate,
            park_speed_mrad_s=100,
            park_timeout_ms=1000,
        )
    )
    s.ack(s.limits())
    s.ack(m.SetRest(q=s.q0))
    flags = s.settled_telemetry().flags
    s.need(flags & TelemetryFlag.LIMITS_SET and flags & TelemetryFlag.REST_SET, "flags not set")
    return f"CONFIGURE, SET_LIMITS, SET_REST OK; {s.rate} Hz telemetry; bad CONFIGURE refused"


def _no_motion_before_arm(s: Suite) -> str:
    before = s.settled_telemetry()
    probe = s.probe
    since = probe.mark()
    seq = probe.send(s.clamped_target())
    tel = s.settled_telemetry()
    s.need(tel.state == State.IDLE, f"state {State(tel.state).name}")
    s.need(tel.last_target_seq != seq or before.last_target_seq == seq, "TARGETS applied in IDLE")
    s.need(not s.events_since(since) & Fault.TARGET_CLAMPED, "TARGETS handled in IDLE")
    s.need(not tel.flags & TelemetryFlag.TORQUE_ON, "torque on while IDLE")
    moved = max(abs(a - b) for a, b in zip(tel.q, s.q0, strict=True)) * ANGLE_LSB
    s.need(moved < 0.01, f"joints moved {moved:.3f} rad")
    return "TARGETS in IDLE ignored, torque off"


def _stall(s: Suite) -> str:
    streams = len(s.streams)
    try:
        return _check_stall(s)
    finally:
        del s.streams[streams:]  # not for the telemetry rate: a stall is no rate


def _check_stall(s: Suite) -> str:
    probe = s.probe
    hold = HOLD_MS / 1e3
    s.arm()
    start = time.monotonic()
    s.stream(1.5)
    give_up = time.monotonic() + 10.0
    while time.monotonic() < give_up:  # a stall still going on: stream until it ends
        tels = probe.telemetry_between(start, time.monotonic())
        if tels and time.monotonic() - tels[-1][0] <= hold:
            break
        s.stream(0.05)
    tels = probe.telemetry_between(start, time.monotonic())
    # A gap in the device's own clock (not in receive times: a busy host only delays reading).
    gaps = [
        i
        for i in range(1, len(tels))
        if ((tels[i][1].mcu_time_us - tels[i - 1][1].mcu_time_us) & 0xFFFFFFFF) > hold * 1e6
    ]
    if not gaps:
        s.disarm()
        return "no stall observed"
    s.stream(0.3)
    t_before, (t_after, first_after) = tels[gaps[0] - 1][0], tels[gaps[0]]
    gap_ms = 1000 * (t_after - t_before)
    watchdog = bool(first_after.faults & Fault.WATCHDOG)
    during = {
        seq
        for seq, (t, msg) in probe.sent.items()
        if isinstance(msg, m.Targets) and t_before + s.period + 0.005 < t < t_after - s.slack
    }
    # Held, or held and already resumed in the same step by a TARGETS sent after the stall
    # (the step handles every frame that arrived after the discarded backlog, then reports:
    # seen when the host was paused too and sent right away as it woke).
    sent = probe.sent.get(first_after.last_target_seq)
    resumed = (
        first_after.state == State.ARMED
        and sent is not None
        and isinstance(sent[1], m.Targets)
        and sent[0] >= t_after - s.slack
    )
    s.need(
        (first_after.state in (State.HOLD, State.LIMP) or resumed) and watchdog,
        f"after a {gap_ms:.0f} ms stall: {State(first_after.state).name}, "
        f"WATCHDOG {'set' if watchdog else 'not set'}",
    )
    later = {tel.last_target_seq for _, tel in probe.telemetry_between(t_after, time.monotonic())}
    applied = later & during
    s.need(not applied, f"{len(applied)} TARGETS sent during a {gap_ms:.0f} ms stall were applied")
    s.disarm()
    state = "resumed by a fresh TARGETS" if resumed else State(first_after.state).name
    return f"{gap_ms:.0f} ms stall: {state} + WATCHDOG, backlog dropped"


def _targets_applied(s: Suite) -> str:
    s.arm()
    seq_before = s.probe.seq
    s.stream(0.3)
    tel = s.settled_telemetry()
    s.need(tel.state == State.ARMED, f"state {State(tel.state).name}")
    s.need(bool(tel.flags & TelemetryFlag.TORQUE_ON), "torque off while ARMED")
    s.need(((tel.last_target_seq - seq_before) & 0xFFFF) < 0x8000, "last_target_seq not updated")
    sent_last = max(seq for seq, (_, msg) in s.probe.sent.items() if isinstance(msg, m.Targets))
    s.need(
        tel.last_target_seq == sent_last, f"last_target_seq {tel.last_target_seq}, sent {sent_last}"
    )
    figure = "last_target_seq follows, pose held"
    if s.allow_motion:
        worst = 0.0
        for j in range(NUM_JOINTS):
            worst = max(worst, _move_one_joint(s, j))
        figure += f"; 12 joints moved {MOTION_STEP} rad: worst error {1000 * worst:.1f} mrad"
    s.disarm()
    return figure


def _move_one_joint(s: Suite, j: int) -> float:
    """Joint ``j`` up by MOTION_STEP and back down, both ramps at MOTION_SPEED; the measured
    error at the top."""
    ramp = MOTION_STEP / MOTION_SPEED
    step = round(MOTION_STEP / ANGLE_LSB)

    def at(fraction: float) -> m.Targets:
        q = list(s.q0)
        q[j] += round(step * min(max(fraction, 0.0), 1.0))
        return m.Targets(q=tuple(q))

    s.stream(ramp, lambda t: at(t / ramp))
    s.stream(0.2, lambda t: at(1.0))
    error = abs(s.telemetry().q[j] - (s.q0[j] + step)) * ANGLE_LSB
    s.stream(ramp, lambda t: at(1.0 - t / ramp))
    s.stream(0.1, lambda t: at(0.0))
    s.need(error < 0.02, f"joint {j} is {error:.3f} rad off its target")
    return error


def _clamping(s: Suite) -> str:
    s.arm()
    s.stream(0.05)
    since = s.probe.mark()
    s.probe.send(s.clamped_target())
    tel = s.settled_telemetry()
    s.need(bool(s.events_since(since) & Fault.TARGET_CLAMPED), "no TARGET_CLAMPED event")
    s.need(abs(tel.q[0] - s.q0[0]) * ANGLE_LSB < 0.01, "joint 0 moved")
    s.stream(0.05)
    s.disarm()
    return f"target {CLAMP_OFFSET * ANGLE_LSB:.1f} rad below the limit: TARGET_CLAMPED"


def _sequence(s: Suite) -> str:
    probe = s.probe
    s.arm()
    s.stream(0.05)
    last = probe.send(m.Targets(q=s.q0))
    tel = s.settled_telemetry()
    s.need(tel.last_target_seq == last, f"last_target_seq {tel.last_target_seq}, sent {last}")
    since = probe.mark()
    probe.send(s.clamped_target(), seq=last)  # d = 0: a duplicate
    s.settled_telemetry()
    dup = s.events_since(since)
    since = probe.mark()
    probe.send(s.clamped_target(), seq=(last - 5) & 0xFFFF)  # d >= 32768: late
    late = s.settled_telemetry()
    s.need(not dup & Fault.TARGET_CLAMPED, "a duplicate TARGETS (d = 0) was applied")
    s.need(
        not s.events_since(since) & Fault.TARGET_CLAMPED and late.last_target_seq == last,
        "a late TARGETS (d >= 32768) was applied",
    )
    s.stream(0.05)
    s.disarm()
    return "duplicate and late TARGETS not applied"


def _speed_limit(s: Suite) -> str:
    s.disarm()
    s.ack(s.limits(joint0_speed=1))
    try:
        s.arm()
        s.stream(0.05)
        q = list(s.q0)
        q[0] += 1
        since = s.probe.mark()
        # Right after a frame at the pose: dt is the 1/300 s minimum, whatever the load.
        s.probe.send(m.Targets(q=s.q0))
        s.probe.send(m.Targets(q=tuple(q)))
        s.settled_telemetry()
        s.need(bool(s.events_since(since) & Fault.SPEED_LIMITED), "no SPEED_LIMITED event")
        s.stream(0.05)
    finally:
        s.disarm()
        s.ack(s.limits())
    return "0.2 mrad step against 1 mrad/s: SPEED_LIMITED"


def _watchdog(s: Suite) -> str:
    """Timed on the device's clock (TELEMETRY ``mcu_time_us``): a busy host only reads late."""
    probe = s.probe
    s.arm()
    since = probe.mark()
    s.stream(0.3)
    last = max(seq for seq, (_, msg) in probe.sent.items() if isinstance(msg, m.Targets))
    applied = probe.wait_for(
        lambda r: isinstance(r, m.Telemetry) and r.last_target_seq == last, 1.0, since=since
    )
    s.need(applied is not None, "the last TARGETS never showed in TELEMETRY")
    hold = probe.wait_for(
        lambda r: isinstance(r, m.Telemetry) and r.state != State.ARMED, 1.0, since=since
    )
    s.need(hold is not None, "no HOLD within 1 s of the last TARGETS")
    limp = probe.wait_for(
        lambda r: isinstance(r, m.Telemetry) and r.state not in (State.ARMED, State.HOLD),
        2.0,
        since=since,
    )
    s.need(limp is not None, "no LIMP within 2 s of HOLD")
    assert applied is not None and hold is not None and limp is not None
    t0, held, limped = (got[1].message for got in (applied, hold, limp))
    hold_after = ((held.mcu_time_us - t0.mcu_time_us) & 0xFFFFFFFF) / 1e6  # type: ignore[attr-defined]
    limp_after = ((limped.mcu_time_us - held.mcu_time_us) & 0xFFFFFFFF) / 1e6  # type: ignore[attr-defined]
    figure = f"HOLD after {1000 * hold_after:.0f} ms, LIMP {1000 * limp_after:.0f} ms later"
    for tel, state in ((held, State.HOLD), (limped, State.LIMP)):
        s.need(
            tel.state == state and bool(tel.faults & Fault.WATCHDOG),  # type: ignore[attr-defined]
            f"{State(tel.state).name} instead of {state.name} (WATCHDOG event expected)",  # type: ignore[attr-defined]
        )
    period, hold_s = s.period, HOLD_MS / 1e3
    s.need(hold_s - period - 0.002 <= hold_after <= hold_s + period + s.slack, figure)
    s.need(abs(limp_after - LIMP_MS / 1e3) <= period + s.slack, figure)
    s.disarm()
    return figure


def _rejected(kind: str) -> Callable[[Suite], str]:
    """A rule: a broken input is rejected and counted, and the next frame decodes."""

    def rule(s: Suite) -> str:
        probe = s.probe
        before = s.settled_telemetry().rx_errors
        stamp = 0xBAD0 + len(kind)
        heartbeat = m.Heartbeat(host_time_us=stamp)
        since = probe.mark()
        expected_acks: list[tuple[int, ErrorCode]] = []
        if kind == "bad_crc":
            chunks = [encode_body(m.Heartbeat.TYPE, probe.seq, heartbeat.pack(), crc_delta=1)]
        elif kind == "truncated":
            chunks = [encode_body(m.Heartbeat.TYPE, probe.seq, heartbeat.pack())[:-4] + b"\x00"]
        elif kind == "oversize":
            chunks = [b"\x00" + b"\x01" * 300 + b"\x00"]
        elif kind == "garbage":
            chunks = [bytes(range(1, 256)) + b"\x00"]
        else:  # malformed: good CRC, but unknown type, wrong size, undefined value
            seqs = [probe.seq + i for i in range(4)]
            not_a_pose = (-32768).to_bytes(2, "little", signed=True) * NUM_JOINTS
            chunks = [
                encode_body(0x7E, seqs[0], b""),
                encode_body(m.Configure.TYPE, seqs[1], b"\x01\x02\x03"),
                encode_body(m.Targets.TYPE, seqs[2], b"\x01"),  # never answered
                encode_body(m.SetRest.TYPE, seqs[3], not_a_pose),
            ]
            probe.seq = (probe.seq + 4) & 0xFFFF
            expected_acks = [
                (seqs[0], ErrorCode.UNKNOWN_TYPE),
                (seqs[1], ErrorCode.BAD_LENGTH),
                (seqs[3], ErrorCode.INVALID_VALUE),
            ]
        for chunk in chunks:
            probe.write(chunk)
        tel = s.settled_telemetry()
        answered = [
            f.message for _, f in probe.log[since:] if isinstance(f.message, m.HeartbeatReply)
        ]
        s.need(not any(r.host_time_us == stamp for r in answered), "the broken frame was answered")
        acks = {
            (f.message.acked_seq, f.message.error)
            for _, f in probe.log[since:]
            if isinstance(f.message, m.Ack)
        }
        for seq, code in expected_acks:
            s.need((seq, code) in acks, f"no ACK {code.name} for seq {seq}")
        if kind == "malformed":
            s.need(all(seq != seqs[2] for seq, _ in acks), "a malformed TARGETS was answered")
        counted = (tel.rx_errors - before) & 0xFFFF
        s.need(counted == len(chunks), f"rx_errors +{counted}, sent {len(chunks)} broken")
        return f"rejected, rx_errors +{counted}, resynchronised"

    return rule


def _estop(s: Suite) -> str:
    probe = s.probe
    s.arm()
    s.stream(0.05)
    s.ack(m.Estop())
    tel = s.settled_telemetry()
    s.need(tel.state == State.ESTOP and not tel.flags & TelemetryFlag.TORQUE_ON, "not ESTOP")
    s.ack(m.Arm(), ErrorCode.ESTOP_LATCHED)
    since = probe.mark()
    probe.send(m.Hello())
    got = probe.wait_for(lambda r: isinstance(r, m.HelloReply), 0.5, since=since)
    s.need(got is not None, "no HELLO_REPLY")
    assert got is not None
    state = got[1].message.state  # type: ignore[attr-defined]
    s.need(state == State.ESTOP, f"HELLO_REPLY state {State(state).name} after a new HELLO")
    s.need(s.settled_telemetry().state == State.ESTOP, "e-stop forgotten after a new HELLO")
    s.ack(m.Disarm(), ErrorCode.ESTOP_LATCHED)
    s.ack(m.ClearEstop())
    seq = probe.send(s.clamped_target())
    tel = s.settled_telemetry()
    s.need(tel.state == State.IDLE, f"after CLEAR: {State(tel.state).name}")
    s.need(not tel.flags & TelemetryFlag.TORQUE_ON, "torque on after CLEAR")
    s.need(tel.last_target_seq != seq, "TARGETS applied after CLEAR without ARM")
    # Decision 5: ESTOP acts before a handshake too.
    probe.send(m.Hello(version=2))
    time.sleep(0.05)
    s.ack(m.Estop())
    probe.send(m.Hello())
    s.need(s.telemetry().state == State.ESTOP, "ESTOP before the handshake did not latch")
    s.ack(m.ClearEstop())
    return "latched through HELLO (reply ESTOP), CLEAR -> IDLE disarmed, acts before handshake"


def _telemetry_rate(s: Suite) -> str:
    counts, span = 0, 0.0
    for start, end in s.streams:
        counts += len(s.probe.telemetry_between(start, end))
        span += end - start
    s.need(span > 0, "no streaming interval to measure")
    rate = counts / span
    figure = f"{rate:.1f} Hz (configured {s.rate})"
    s.need(abs(rate - s.rate) <= (0.1 + s.slack) * s.rate, figure)
    return figure


def _rtt(s: Suite) -> str:
    probe = s.probe
    rtts = []
    for i in range(50):
        since = probe.mark()
        stamp = 0x10000 + i
        sent = time.monotonic()
        probe.send(m.Heartbeat(host_time_us=stamp))
        got = probe.wait_for(
            lambda r, st=stamp: isinstance(r, m.HeartbeatReply) and r.host_time_us == st,
            0.2,
            since=since,
        )
        s.need(got is not None, f"heartbeat {i} not answered within 200 ms")
        assert got is not None
        rtts.append(1000 * (got[0] - sent))
        time.sleep(0.005)
    p50, p99 = np.percentile(rtts, [50, 99])
    return f"p50 {p50:.2f} ms, p99 {p99:.2f} ms (50 heartbeats)"


RULES: tuple[tuple[str, Callable[[Suite], str], str], ...] = (
    ("version_refusal", _version_refusal, "HELLO_REPLY v1; NO_HANDSHAKE; no telemetry"),
    ("handshake", _handshake, "HELLO_REPLY v1, 12 joints; telemetry"),
    ("configure", _configure, "CONFIGURE/SET_LIMITS/SET_REST OK; bad value refused"),
    ("no_motion_before_arm", _no_motion_before_arm, "TARGETS ignored until ARM"),
    (
        "stall",
        _stall,
        "after a stall: HOLD/LIMP (or resumed by a fresh target) + WATCHDOG; backlog not applied",
    ),
    ("targets_applied", _targets_applied, "ARMED; last_target_seq = last sent"),
    ("clamping", _clamping, "TARGET_CLAMPED; nothing moves"),
    ("sequence", _sequence, "d = 0 and d >= 32768 not applied"),
    ("speed_limit", _speed_limit, "SPEED_LIMITED"),
    ("watchdog", _watchdog, "HOLD 100 ms (+1 period + slack), LIMP 1 s later"),
    ("reject_bad_crc", _rejected("bad_crc"), "ignored, rx_errors +1"),
    ("reject_truncated", _rejected("truncated"), "ignored, rx_errors +1"),
    ("reject_oversize", _rejected("oversize"), "ignored, rx_errors +1"),
    ("reject_malformed", _rejected("malformed"), "ACK codes, rx_errors +4"),
    ("reject_garbage", _rejected("garbage"), "ignored, rx_errors +1"),
    ("estop", _estop, "latched through HELLO; CLEAR -> IDLE"),
    ("telemetry_rate", _telemetry_rate, "configured rate +-10 %"),
    ("rtt", _rtt, "every HEARTBEAT answered"),
)
"""(name, rule, what is expected), in the order they run."""
