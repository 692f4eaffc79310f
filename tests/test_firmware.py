"""The firmware state machine, pure: bytes and a fake clock in, messages out; no pty, no sleep.

One test (at least) per protocol decision of serial_protocol.md section 11, and the rules the
emulator used to be tested for over a pty.
"""

from __future__ import annotations

import numpy as np
import pytest

import gaitlab.serial as p
from gaitlab.serial import ErrorCode, Fault, State, TelemetryFlag
from gaitlab.serial.firmware import Defect, Firmware, LagServos

E = ErrorCode


class Host:
    """Drives a Firmware with a fake clock: ``send`` frames it, ``advance`` ticks it at 1 kHz."""

    def __init__(self, firmware: Firmware) -> None:
        self.fw = firmware
        self.now = 0.0
        self.seq = 0
        self.out: list[p.Message] = []

    def raw(self, data: bytes) -> list[p.Message]:
        replies = self.fw.feed(data, self.now)
        self.out += replies
        return replies

    def send(self, msg: p.Message, seq: int | None = None) -> list[p.Message]:
        if seq is None:
            seq, self.seq = self.seq, self.seq + 1
        return self.raw(p.encode_frame(msg, seq))

    def ack(self, msg: p.Message) -> ErrorCode:
        (reply,) = self.send(msg)
        assert isinstance(reply, p.Ack) and reply.acked_type == msg.TYPE
        return reply.error

    def advance(self, seconds: float, dt: float = 1e-3) -> list[p.Telemetry]:
        out = []
        for _ in range(round(seconds / dt)):
            self.now += dt
            self.fw.check_watchdog(self.now)
            out += self.fw.tick(self.now)
        self.out += out
        return out

    def telemetry(self) -> p.Telemetry:
        return self.fw.telemetry(self.now)


Q0 = np.linspace(-0.3, 0.3, 12)
LOWER, UPPER = Q0 - 0.5, Q0 + 0.5


def make(**kwargs) -> Host:
    return Host(Firmware(LagServos(Q0), **kwargs))


def ready(**kwargs) -> Host:
    """Handshake done, limits set (max speed 2 rad/s), rest pose Q0: IDLE."""
    host = make(**kwargs)
    host.send(p.Hello())
    assert host.ack(p.Configure(telemetry_rate_hz=100)) == E.OK
    assert host.ack(p.SetLimits.from_radians(LOWER, UPPER, np.full(12, 2.0))) == E.OK
    assert host.ack(p.SetRest.from_radians(Q0)) == E.OK
    return host


def armed(**kwargs) -> Host:
    host = ready(**kwargs)
    assert host.ack(p.Arm()) == E.OK
    return host


def targets(q) -> p.Targets:
    return p.Targets.from_radians(q)


# ---------------------------------------------------------------------------- handshake


def test_commands_before_the_handshake_are_refused_except_the_estop():
    host = make()
    assert host.ack(p.Arm()) == E.NO_HANDSHAKE
    assert host.ack(p.Configure()) == E.NO_HANDSHAKE
    assert host.advance(0.1) == []  # no telemetry before a handshake
    # Decision 5: ESTOP acts before a handshake, and is answered OK.
    assert host.ack(p.Estop()) == E.OK
    assert host.fw.state == State.ESTOP


def test_a_mismatching_hello_is_answered_but_opens_no_session():
    host = make()
    (reply,) = host.send(p.Hello(version=2))
    assert isinstance(reply, p.HelloReply) and reply.version == 1
    assert not host.fw.handshake_ok
    assert host.ack(p.Arm()) == E.NO_HANDSHAKE
    assert host.advance(0.05) == []
    (reply,) = host.send(p.Hello(joint_count=8))
    assert reply.joint_count == 12 and not host.fw.handshake_ok


def test_heartbeat_is_ignored_before_the_handshake_and_answered_after():
    """Decision 3."""
    host = make()
    assert host.send(p.Heartbeat(host_time_us=42)) == []
    assert host.fw.rx_errors == 0  # ignored, not an error
    host.send(p.Hello())
    (reply,) = host.send(p.Heartbeat(host_time_us=42))
    assert isinstance(reply, p.HeartbeatReply) and reply.host_time_us == 42


def test_targets_are_never_answered():
    host = armed()
    assert host.send(targets(Q0)) == []


@pytest.mark.parametrize(
    ("state_setup", "expected"),
    [
        (lambda h: None, State.IDLE),
        (lambda h: h.ack(p.Arm()), State.IDLE),  # a HELLO while ARMED disarms first
        (lambda h: h.ack(p.Estop()), State.ESTOP),
    ],
)
def test_hello_reply_reports_the_state_after_the_hello(state_setup, expected):
    """Decision 8."""
    host = ready()
    state_setup(host)
    (reply,) = host.send(p.Hello())
    assert reply.state == expected == host.fw.state


# ---------------------------------------------------------------------------- arming, targets


def test_full_command_rules():
    host = make()
    host.send(p.Hello())
    assert host.ack(p.Arm()) == E.NOT_CONFIGURED  # no limits yet
    assert host.ack(p.Configure(hold_timeout_ms=5)) == E.INVALID_VALUE
    assert host.ack(p.SetLimits.from_radians(UPPER, LOWER, np.ones(12))) == E.INVALID_VALUE
    assert host.ack(p.SetLimits.from_radians(LOWER, UPPER, np.ones(12))) == E.OK
    assert host.ack(p.SetRest.from_radians(Q0 + 3.0)) == E.INVALID_VALUE  # outside the limits
    assert host.ack(p.Arm()) == E.OK
    assert host.ack(p.Arm()) == E.OK  # idempotent
    assert host.ack(p.Configure()) == E.BAD_STATE  # no reconfiguration while armed
    assert host.ack(p.Disarm()) == E.OK and host.fw.state == State.IDLE
    host.fw.inject_fault(Fault.SERVO_ERROR, host.now)
    assert host.fw.state == State.FAULT and host.ack(p.Arm()) == E.FAULT_ACTIVE
    assert host.ack(p.ClearEstop()) == E.FAULT_ACTIVE
    host.fw.inject_fault(Fault.SERVO_ERROR, host.now, active=False)
    assert host.ack(p.ClearEstop()) == E.OK and host.fw.state == State.IDLE


def test_calibration_while_holding_a_pose_is_accepted_only_if_it_clamps_nothing():
    """Section 5.6: SET_LIMITS while ARMED or HOLD only when the held target and setpoint stay
    within the new limits; SET_REST within the limits in every state; CONFIGURE never."""
    host = armed()
    held = Q0 + 0.1
    for _ in range(4):  # reached at 2 rad/s well within 0.2 s
        host.send(targets(held))
        host.advance(0.05)
    sent = p.decode_angles(targets(held).q)  # the held target, on the wire's grid
    assert np.allclose(host.fw.setpoint, sent, atol=p.ANGLE_LSB)
    speed = np.full(12, 2.0)
    clamping = LOWER.copy()
    clamping[4] = sent[4] + 2 * p.ANGLE_LSB  # the new lower limit above the held target
    assert host.ack(p.SetLimits.from_radians(clamping, UPPER, speed)) == E.BAD_STATE
    assert np.array_equal(
        host.fw.lower, p.decode_angles(p.SetLimits.from_radians(LOWER, UPPER, speed).lower)
    )
    assert host.ack(p.SetLimits.from_radians(UPPER, LOWER, speed)) == E.INVALID_VALUE
    # The upper limit exactly at the held target: accepted, nothing clamped, nothing moves.
    narrower = sent.copy()
    assert host.ack(p.SetLimits.from_radians(LOWER + 0.1, narrower, speed)) == E.OK
    assert host.fw.state == State.ARMED and np.array_equal(host.fw.upper, sent)
    host.send(targets(held))
    tels = host.advance(0.03)
    assert not any(t.faults & (Fault.TARGET_CLAMPED | Fault.SPEED_LIMITED) for t in tels)
    assert np.allclose(host.fw.setpoint, sent, atol=p.ANGLE_LSB) and host.fw.state == State.ARMED
    assert host.ack(p.SetRest.from_radians(sent + 0.05)) == E.INVALID_VALUE  # beyond the limit
    assert host.ack(p.SetRest.from_radians(sent - 0.05)) == E.OK
    assert np.allclose(host.fw.rest, sent - 0.05, atol=p.ANGLE_LSB)
    assert host.ack(p.Configure()) == E.BAD_STATE
    host.advance(0.15)  # no targets: HOLD, the same rule
    assert host.fw.state == State.HOLD
    assert host.ack(p.SetLimits.from_radians(clamping, UPPER, speed)) == E.BAD_STATE
    assert host.ack(p.SetLimits.from_radians(LOWER, UPPER, speed)) == E.OK
    assert host.fw.state == State.HOLD and host.fw.torque


def test_nothing_moves_before_arm_and_arm_starts_from_the_measured_pose():
    host = ready()
    host.send(targets(Q0 + 0.2))
    host.advance(0.2)
    assert np.array_equal(host.fw.servos.q, Q0) and not host.fw.applied_targets
    assert host.fw.counts["targets_ignored"] == 1
    host.ack(p.Arm())
    assert np.allclose(host.fw.setpoint, Q0)  # seeded from the measured pose: no jump
    host.advance(0.05)
    assert np.allclose(host.fw.servos.q, Q0)


def test_targets_are_clamped_slewed_and_reported():
    host = armed()
    goal = Q0.copy()
    goal[0] = UPPER[0] + 0.4  # beyond the limit
    host.send(targets(goal))
    tels = host.advance(0.011)
    assert any(t.faults & Fault.TARGET_CLAMPED for t in tels) and tels[-1].state == State.ARMED
    host.advance(0.5)
    assert host.fw.setpoint[0] == pytest.approx(UPPER[0], abs=p.ANGLE_LSB)
    assert not host.advance(0.02)[-1].faults & Fault.TARGET_CLAMPED  # an event: reported once


def test_speed_limit_is_checked_on_the_clamped_target_against_the_previous_one():
    """Decision 6: |q_new - q_prev| > 2 max_speed dt after clamping, dt >= 1/300 s; the first
    target after ARM against the seeded measured pose."""
    host = armed()  # max speed 2 rad/s: 2 x 2 x 1/300 = 13.3 mrad allowed at once
    q = Q0.copy()
    q[3] += 0.013
    host.send(targets(q))
    assert not host.fw.telemetry(host.now).faults & Fault.SPEED_LIMITED
    q[3] += 0.014
    host.send(targets(q))  # dt = 0 -> 1/300 s: 14 mrad > 13.3 mrad
    assert host.fw.telemetry(host.now).faults & Fault.SPEED_LIMITED
    host.now += 0.15  # 2 x 2 x 0.15 = 0.6 rad allowed
    far = q.copy()
    far[3] = UPPER[3] + 5.0  # raw jump of 5 rad, but clamped to within 0.6 rad of q
    assert abs(UPPER[3] - q[3]) < 0.6
    host.send(targets(far))
    faults = host.fw.telemetry(host.now).faults
    assert faults & Fault.TARGET_CLAMPED and not faults & Fault.SPEED_LIMITED


def test_duplicate_and_late_targets_are_never_applied():
    """Decision 2: only d in 1..32767; d = 0 counts as a duplicate, not an rx error."""
    host = armed()
    host.send(targets(Q0), seq=100)
    host.send(targets(Q0 + 0.01), seq=100)  # duplicate
    host.send(targets(Q0 + 0.01), seq=95)  # late
    assert [s for s, _ in host.fw.applied_targets] == [100]
    assert host.fw.counts["duplicates"] == 1 and host.fw.counts["late"] == 1
    assert host.fw.rx_errors == 0
    host.send(targets(Q0), seq=100 + 32767)  # the largest step forward still applies
    assert host.fw.last_target_seq == 100 + 32767
    # After HELLO the first TARGETS applies whatever its seq.
    host.send(p.Hello())
    host.ack(p.Arm())
    host.send(targets(Q0), seq=3)
    assert host.fw.last_target_seq == 3


def test_seq_defect_applies_duplicates():
    host = armed(defects=[Defect.SEQ])
    host.send(targets(Q0), seq=100)
    host.send(targets(Q0), seq=100)
    host.send(targets(Q0), seq=90)
    assert [s for s, _ in host.fw.applied_targets] == [100, 100, 90]


# ---------------------------------------------------------------------------- watchdog


def test_watchdog_holds_after_hold_timeout_then_goes_limp_and_parks():
    host = armed()
    host.send(targets(Q0 + 0.02))
    host.advance(0.098)
    assert host.fw.state == State.ARMED  # never early
    tel = host.advance(0.012)
    assert host.fw.state == State.HOLD and any(t.faults & Fault.WATCHDOG for t in tel)
    assert host.fw.torque and np.allclose(host.fw.setpoint, Q0 + 0.02, atol=p.ANGLE_LSB)
    host.send(targets(Q0 + 0.02))  # targets again: back to ARMED
    assert host.fw.state == State.ARMED
    host.advance(0.1 + 0.999)
    assert host.fw.state == State.HOLD
    tel = host.advance(0.012)
    assert host.fw.state == State.LIMP and any(t.faults & Fault.WATCHDOG for t in tel)
    host.advance(1.0)  # parks at the rest pose (Q0) at 0.5 rad/s, then torque off
    assert not host.fw.torque and np.allclose(host.fw.servos.q, Q0, atol=0.011)


def test_watchdog_defect_never_fires():
    host = armed(defects=[Defect.WATCHDOG])
    host.send(targets(Q0))
    host.advance(2.0)
    assert host.fw.state == State.ARMED


def test_a_stalled_loop_fires_the_watchdog_before_reading_and_drops_the_backlog():
    """Decision 11: the watchdog runs first; a gap beyond hold+limp goes straight to LIMP."""
    host = armed()
    host.send(targets(Q0))
    host.advance(0.05)
    host.now += 0.5  # the loop stalls for 0.5 s
    assert host.fw.check_watchdog(host.now)  # stalled: the caller drops its backlog
    assert host.fw.state == State.HOLD
    assert host.fw.telemetry(host.now).faults & Fault.WATCHDOG
    host.send(targets(Q0))  # a TARGETS arriving after the stall applies as usual
    assert host.fw.state == State.ARMED
    host.now += 1.5
    assert host.fw.check_watchdog(host.now) and host.fw.state == State.LIMP


def test_a_partly_received_frame_is_dropped_with_the_backlog():
    host = armed()
    frame = p.encode_frame(targets(Q0), 50)
    host.raw(frame[:10])
    host.now += 0.5
    assert host.fw.check_watchdog(host.now)
    host.raw(frame[10:])  # the rest of a frame from before the stall: never applied
    assert not host.fw.applied_targets
    assert host.fw.rx_errors == 0  # discarded input is not an rx error


def test_stall_defect_applies_the_backlog():
    host = armed(defects=[Defect.STALL])
    host.send(targets(Q0))
    host.now += 0.5
    assert not host.fw.check_watchdog(host.now)
    host.send(targets(Q0))
    host.advance(0.002)
    assert host.fw.state == State.ARMED and len(host.fw.applied_targets) == 2


# ---------------------------------------------------------------------------- e-stop


def test_estop_latches_across_hello_and_clear_leaves_it_disarmed():
    host = armed()
    assert host.ack(p.Estop()) == E.OK
    assert host.fw.state == State.ESTOP and not host.fw.torque
    assert host.ack(p.Arm()) == E.ESTOP_LATCHED
    assert host.ack(p.Disarm()) == E.ESTOP_LATCHED
    (reply,) = host.send(p.Hello())
    assert reply.state == State.ESTOP and host.fw.state == State.ESTOP
    assert host.ack(p.ClearEstop()) == E.OK
    assert host.fw.state == State.IDLE and not host.fw.torque
    host.send(targets(Q0))
    assert not host.fw.applied_targets


def test_estop_defect_forgets_the_estop_on_hello():
    host = armed(defects=[Defect.ESTOP])
    host.ack(p.Estop())
    (reply,) = host.send(p.Hello())
    assert reply.state == State.IDLE


# ---------------------------------------------------------------------------- rejections


def _framed(type_id, seq, payload=b"", crc_delta=0):
    return p.encode_body(type_id, seq, payload, crc_delta=crc_delta)


def test_rx_errors_count_every_rejection_and_raise_the_event():
    """Decision 4: framing, oversize, short, CRC, unknown type, size, undefined value count;
    empty chunks, duplicates and refused commands do not."""
    host = armed()
    host.send(targets(Q0), seq=500)
    host.advance(0.011)
    not_a_pose = (-32768).to_bytes(2, "little", signed=True) * 12
    counted = [
        b"\x00\x05\x11\x22\x00",  # COBS code past the end
        b"\x00" + b"\x01" * 300 + b"\x00",  # oversize
        b"\x00" + p.cobs_encode(b"\x10\x01\x00\xce") + b"\x00",  # 4 bytes: too short
        _framed(p.Arm.TYPE, 1, crc_delta=1),
        _framed(0x7E, 2),
        _framed(p.Configure.TYPE, 3, b"\x01"),
        _framed(p.Targets.TYPE, 4, not_a_pose),
        _framed(p.SetLimits.TYPE, 5, not_a_pose * 3),
    ]
    for i, chunk in enumerate(counted, start=1):
        host.raw(chunk)
        assert host.fw.rx_errors == i, chunk
    assert host.telemetry().faults & Fault.RX_ERROR
    assert not host.telemetry().faults & Fault.RX_ERROR  # an event: once
    host.raw(b"\x00\x00\x00")  # empty chunks
    host.send(targets(Q0), seq=500)  # duplicate
    host.ack(p.Configure())  # BAD_STATE: refused, not rejected
    assert host.fw.rx_errors == len(counted)
    assert host.telemetry().rx_errors == len(counted)


def test_rejected_frames_with_a_good_crc_are_answered_except_hello_heartbeat_targets():
    """Decision 3: a rejected HELLO, HEARTBEAT or TARGETS frame is never answered."""
    host = ready()
    assert host.raw(_framed(0x7E, 100)) == [p.Ack(acked_type=0x7E, acked_seq=100, code=1)]
    (ack,) = host.raw(_framed(p.SetRest.TYPE, 101, b"\x01"))
    assert ack.error == E.BAD_LENGTH and ack.acked_seq == 101
    (ack,) = host.raw(
        _framed(p.SetRest.TYPE, 102, (-32768).to_bytes(2, "little", signed=True) * 12)
    )
    assert ack.error == E.INVALID_VALUE
    for type_id in (p.Hello.TYPE, p.Heartbeat.TYPE, p.Targets.TYPE):
        assert host.raw(_framed(type_id, 103, b"\x01")) == []
    assert host.raw(_framed(p.Arm.TYPE, 104, crc_delta=1)) == []  # bad CRC: nobody answers
    assert host.fw.rx_errors == 7


def test_crc_defect_accepts_a_bad_crc():
    host = ready(defects=[Defect.CRC])
    (reply,) = host.raw(
        _framed(p.Heartbeat.TYPE, 9, p.Heartbeat(host_time_us=7).pack(), crc_delta=1)
    )
    assert isinstance(reply, p.HeartbeatReply) and reply.host_time_us == 7


# ---------------------------------------------------------------------------- telemetry


def test_telemetry_at_the_configured_rate_and_reflecting_the_last_command():
    host = ready()
    tel = host.advance(1.0)
    assert 100 <= len(tel) <= 101  # Configure(telemetry_rate_hz=100), both ends counted
    host.ack(p.Arm())
    assert host.advance(0.011)[-1].state == State.ARMED
    assert tel[-1].flags & TelemetryFlag.LIMITS_SET and tel[-1].flags & TelemetryFlag.REST_SET


def test_imu_fields_without_an_imu():
    """Decision 10: identity quaternion, zero gyro and accel, IMU_VALID cleared."""
    tel = ready().telemetry()
    assert tel.imu_quat == (16384, 0, 0, 0) and tel.imu_gyro == (0, 0, 0)
    assert tel.imu_accel == (0, 0, 0) and not tel.flags & TelemetryFlag.IMU_VALID


def test_without_position_feedback_the_setpoint_is_reported_as_estimated():
    host = Host(Firmware(LagServos(Q0), position_feedback=False))
    host.send(p.Hello())
    tel = host.telemetry()
    assert tel.flags & TelemetryFlag.Q_ESTIMATED
    assert np.allclose(tel.q_rad, Q0, atol=p.ANGLE_LSB)
