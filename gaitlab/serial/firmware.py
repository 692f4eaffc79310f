"""The firmware side of the protocol as a pure state machine: bytes and a clock in, messages out.

:class:`Firmware` implements ``serial_protocol.md`` as a microcontroller would (handshake,
arm/disarm, the latched e-stop, the command watchdog with HOLD then LIMP, joint and speed limits
with their events, parking at the rest pose, telemetry at the configured rate) with no I/O, no
threads and no clock of its own: every call takes ``now`` [s], so tests drive it with a fake
clock, deterministically. The emulator (:mod:`gaitlab.serial.emulator`) runs it on a pty.

One loop iteration of a firmware, in this order (decision 11):

1. :meth:`Firmware.check_watchdog` with the current time, *before* reading input; True means the
   loop was stalled for longer than ``hold_timeout``: the caller discards its receive backlog;
2. :meth:`Firmware.feed` with the bytes received (or :meth:`Firmware.handle` per decoded frame);
3. :meth:`Firmware.tick`: slew the setpoints, step the servos, send TELEMETRY when due.

:class:`Defect` breaks one rule on purpose, so that a test can show the conformance suite fail.
"""

from __future__ import annotations

import enum
import math
from collections import Counter, deque
from collections.abc import Collection
from typing import Protocol

import numpy as np

from gaitlab.serial import codes as c
from gaitlab.serial import messages as m
from gaitlab.serial.codes import ErrorCode, Fault, State, TelemetryFlag
from gaitlab.serial.framing import Frame, FrameDecoder
from gaitlab.serial.units import (
    ACCEL_LSB,
    ANGLE_LSB,
    GYRO_LSB,
    MAX_ANGLE,
    decode_angles,
    encode_angles,
)

__all__ = ["FIRMWARE_VERSION", "Defect", "Firmware", "ImuReading", "LagServos", "Servos"]

FIRMWARE_VERSION = (0, 2)
"""(major, minor) announced in HELLO_REPLY."""

SPEED_CHECK_SLACK = 2.0
"""A target is flagged SPEED_LIMITED when it moved more than this times max_speed x dt."""

MIN_SPEED_DT = 1.0 / 300.0
"""Shortest dt [s] of the speed-limit check (decision 6)."""

MAX_SLEW_DT = 0.02
"""Longest time step [s] the setpoint slews over in one tick (a stalled loop slews nothing)."""

HOLD_TOLERANCE = 0.5 * ANGLE_LSB
"""SET_LIMITS while driving: the held setpoint may be this far [rad] beyond a new limit (float
rounding of the slew, less than one wire count)."""

PARK_TOLERANCE = 0.01
"""Parking is done when every servo is within this [rad] of the rest pose."""

LOW_BATTERY_V = 0.8 * 12.6
"""LOW_BATTERY below this voltage [V] (80 % of a full 3S pack)."""

_DRIVING = (State.ARMED, State.HOLD)

_COUNTERS = (
    "targets_ignored",
    "duplicates",
    "late",
    "targets_clamped",
    "speed_flags",
    "telemetry_sent",
    "stalls",
)


class Defect(str, enum.Enum):
    """A rule broken on purpose (``gaitlab emulate --defect``): the suite must catch each."""

    WATCHDOG = "watchdog"
    """The command watchdog never fires."""
    ESTOP = "estop"
    """The e-stop is not latched across a new HELLO (the HELLO clears it)."""
    CRC = "crc"
    """Frames with a bad CRC are accepted."""
    SEQ = "seq"
    """Duplicate and late TARGETS are applied."""
    STALL = "stall"
    """After a stalled loop the receive backlog is applied (no watchdog check first)."""


ImuReading = tuple[np.ndarray, np.ndarray, np.ndarray]
"""(quaternion w, x, y, z world from body; gyro [rad/s]; specific force [m/s^2], body frame)."""


class Servos(Protocol):
    """What the firmware drives: 12 servos, measured angles, optionally an IMU."""

    q: np.ndarray
    """(12,) measured servo angles [rad]."""

    def step(self, setpoint: np.ndarray, torque: bool, dt: float) -> None:
        """Advance by ``dt`` [s] towards ``setpoint`` (12,) [rad] if ``torque``, else go limp."""

    def imu(self) -> ImuReading | None:
        """The IMU reading, or None without an IMU."""


class LagServos:
    """Hobby servos: a first-order lag of time constant ``tau`` [s], capped at ``speed``
    [rad/s]; limp servos stay where they are."""

    def __init__(self, q0: np.ndarray, *, speed: float = 7.0, tau: float = 0.015) -> None:
        self.q = np.array(q0, dtype=float).ravel()
        self.speed, self.tau = float(speed), float(tau)

    def step(self, setpoint: np.ndarray, torque: bool, dt: float) -> None:
        if torque and dt > 0:
            alpha = 1.0 - math.exp(-dt / self.tau)
            limit = self.speed * dt
            self.q += np.clip((setpoint - self.q) * alpha, -limit, limit)

    def imu(self) -> ImuReading | None:
        return None


class Firmware:
    """The firmware state machine; every method takes the current time ``now`` [s].

    Args:
        servos: what it drives (for example :class:`LagServos`).
        now: the time of power-up [s].
        protocol_version, joint_count: announced in HELLO_REPLY (others let a test check that
            the host refuses them).
        telemetry_rate: telemetry rate [Hz] until the host configures one.
        battery_voltage: reported battery voltage [V], or None for no battery sensing.
        position_feedback: the servos report their position; without, telemetry reports the
            setpoint with the Q_ESTIMATED flag.
        defects: rules to break on purpose.
    """

    def __init__(
        self,
        servos: Servos,
        *,
        now: float = 0.0,
        protocol_version: int = c.PROTOCOL_VERSION,
        joint_count: int = c.NUM_JOINTS,
        telemetry_rate: float = 100.0,
        battery_voltage: float | None = 12.3,
        position_feedback: bool = True,
        defects: Collection[Defect] = (),
    ) -> None:
        if not (math.isfinite(telemetry_rate) and 1 <= telemetry_rate <= 1000):
            raise c.ProtocolError(f"telemetry_rate: must be in [1, 1000] Hz, got {telemetry_rate}")
        self.servos = servos
        self.protocol_version = int(protocol_version)
        self.joint_count = int(joint_count)
        self.battery_voltage = battery_voltage
        self.position_feedback = bool(position_feedback)
        self.defects = frozenset(Defect(d) for d in defects)
        self._default_period = 1.0 / float(telemetry_rate)
        self.applied_targets: deque[tuple[int, tuple[int, ...]]] = deque(maxlen=200_000)
        """(seq, raw int16 targets) of every TARGETS frame applied, as received."""
        self.state_log: list[tuple[float, State]] = []
        """(time [s], state) at every state change."""
        self.boot(now)

    # -- state -------------------------------------------------------------------------------

    def boot(self, now: float) -> None:
        """Power-up (or a brownout): BOOT -> IDLE, no handshake, defaults, counters zero."""
        self._t0 = now
        self.state = State.BOOT
        self.state_log.append((now, State.BOOT))
        self.handshake_ok = False
        self.torque = False
        self._parking = False
        self._park_started = 0.0
        self.conditions = Fault(0)
        self._events = Fault(0)
        self.hold_timeout, self.limp_timeout = 0.1, 1.0
        self.park_speed, self.park_timeout = 0.5, 3.0
        self.telemetry_period = self._default_period
        n = c.NUM_JOINTS
        self.limits_set = False
        self.lower, self.upper = np.full(n, -MAX_ANGLE), np.full(n, MAX_ANGLE)
        self.max_speed = np.full(n, 1.0)
        self.rest: np.ndarray | None = None
        self.setpoint = self.servos.q.copy()
        self._target = self.setpoint.copy()
        self._last_target_time = now
        self.last_target_seq = 0
        self._last_applied_seq: int | None = None
        self._hold_started = now
        self.streaming_since: float | None = None
        """When the first TARGETS after the last ARM was applied (None: not since)."""
        self._last_loop = now
        self._last_tick = now
        self._next_telemetry = now
        self._tx_seq = 0
        self._replies: list[m.Message] = []
        self.decoder = FrameDecoder(
            on_reject=self._on_reject, check_crc=Defect.CRC not in self.defects
        )
        self.counts: Counter[str] = Counter(dict.fromkeys(_COUNTERS, 0))
        """Firmware counters (the names in ``_COUNTERS``)."""
        self._set_state(State.IDLE, now)

    def _set_state(self, state: State, now: float) -> None:
        if state != self.state:
            self.state = state
            self.state_log.append((now, state))
        if state not in _DRIVING:
            self.streaming_since = None

    @property
    def rx_errors(self) -> int:
        """Frames from the host rejected since boot (decision 4)."""
        return self.decoder.stats.rejected

    def inject_fault(self, fault: Fault, now: float, active: bool = True) -> None:
        """Raise or clear a fault condition (OVER_TEMPERATURE and SERVO_ERROR enter FAULT)."""
        if active:
            self.conditions |= fault
            if fault & c.FAULT_STATE_CAUSES and self.state != State.ESTOP:
                self._torque_off()
                self._set_state(State.FAULT, now)
        else:
            self.conditions &= ~fault

    # -- one loop iteration ------------------------------------------------------------------

    def check_watchdog(self, now: float) -> bool:
        """Run the command watchdog at ``now``, before any input is read. True if the loop was
        stalled (more than ``hold_timeout`` since the previous iteration): the caller must then
        discard the bytes already waiting in its receive buffer (decision 11)."""
        gap = now - self._last_loop
        self._last_loop = now
        stalled = gap > self.hold_timeout
        if stalled and Defect.STALL in self.defects:
            return False  # the defect: read the backlog first, as if no time had passed
        self._watchdog(now)
        if stalled:
            self.counts["stalls"] += 1
            self.decoder.discard_partial()
        return stalled

    def feed(self, data: bytes, now: float) -> list[m.Message]:
        """Decode received bytes and handle every frame; return the replies, in order."""
        for frame in self.decoder.feed_frames(data):
            self._replies += self.handle(frame, now)
        replies, self._replies = self._replies, []
        return replies

    def tick(self, now: float) -> list[m.Message]:
        """The control step: watchdog, slew the setpoints, step the servos, and TELEMETRY if it
        is due (built now, so that it reflects every command handled before, section 5)."""
        self.check_watchdog(now)
        dt = max(0.0, now - self._last_tick)
        self._last_tick = now
        slew = min(dt, MAX_SLEW_DT)
        if self.state in _DRIVING:
            step = self.max_speed * slew
            self.setpoint += np.clip(self._target - self.setpoint, -step, step)
        elif self._parking:
            assert self.rest is not None
            step = self.park_speed * slew
            self.setpoint += np.clip(self.rest - self.setpoint, -step, step)
            done = np.max(np.abs(self.rest - self.servos.q)) < PARK_TOLERANCE
            if done or now - self._park_started > self.park_timeout:
                self._torque_off()
        self.servos.step(self.setpoint, self.torque, dt)
        if not self.torque:
            self.setpoint = self.servos.q.copy()  # an unpowered servo's setpoint follows its shaft
        out: list[m.Message] = []
        if self.handshake_ok and now >= self._next_telemetry:
            out.append(self.telemetry(now))
            self.counts["telemetry_sent"] += 1
            self._next_telemetry = max(self._next_telemetry + self.telemetry_period, now)
        return out

    def next_seq(self) -> int:
        """The sequence number of the next frame sent (then incremented, modulo 65536)."""
        seq, self._tx_seq = self._tx_seq, (self._tx_seq + 1) & 0xFFFF
        return seq

    def _watchdog(self, now: float) -> None:
        if Defect.WATCHDOG in self.defects:
            return
        if self.state == State.ARMED and now - self._last_target_time > self.hold_timeout:
            self._hold_started = self._last_target_time + self.hold_timeout  # when it was due
            self._set_state(State.HOLD, now)
            self._events |= Fault.WATCHDOG
        if self.state == State.HOLD and now - self._hold_started > self.limp_timeout:
            self._set_state(State.LIMP, now)
            self._events |= Fault.WATCHDOG
            self._start_parking(now)

    # -- frames ------------------------------------------------------------------------------

    def _on_reject(self, error: c.DecodeError) -> None:
        """Every rejection counts (rx_errors, RX_ERROR); one with a good CRC is answered with
        its code, unless it is a HELLO, HEARTBEAT or TARGETS frame (decisions 3 and 4)."""
        self._events |= Fault.RX_ERROR
        if not error.reason.past_crc or error.type_id in m.UNANSWERED_REJECTS:
            return
        code = {
            c.RejectReason.UNKNOWN_TYPE: ErrorCode.UNKNOWN_TYPE,
            c.RejectReason.BAD_LENGTH: ErrorCode.BAD_LENGTH,
        }.get(error.reason, ErrorCode.INVALID_VALUE)
        assert error.type_id is not None and error.seq is not None
        self._replies.append(m.Ack(acked_type=error.type_id, acked_seq=error.seq, code=code))

    def handle(self, frame: Frame, now: float) -> list[m.Message]:
        """Handle one decoded frame; return the replies (decision 3: HELLO -> HELLO_REPLY,
        HEARTBEAT -> HEARTBEAT_REPLY after a handshake, TARGETS -> none, others -> ACK)."""
        msg = frame.message
        if msg.DIRECTION is not c.Direction.HOST_TO_MCU:
            return []
        if isinstance(msg, m.Hello):
            return [self._on_hello(msg, now)]
        if isinstance(msg, m.Heartbeat):
            if not self.handshake_ok:
                return []  # ignored before a handshake: no reply, not an error
            return [m.HeartbeatReply(host_time_us=msg.host_time_us, mcu_time_us=self._us(now))]
        if isinstance(msg, m.Targets):
            self._on_targets(frame.seq, msg, now)
            return []
        allowed = self.handshake_ok or isinstance(msg, m.Estop)  # e-stop: always (decision 5)
        code = self._command(msg, now) if allowed else ErrorCode.NO_HANDSHAKE
        return [m.Ack(acked_type=msg.TYPE, acked_seq=frame.seq, code=code)]

    def _on_hello(self, msg: m.Hello, now: float) -> m.HelloReply:
        ok = msg.version == self.protocol_version and msg.joint_count == self.joint_count
        if self.state in _DRIVING:
            self._disarm(now)  # a new session never inherits an armed robot
        if self.state == State.ESTOP and Defect.ESTOP in self.defects:
            self._set_state(State.IDLE, now)  # the defect: a HELLO forgets the e-stop
        self.handshake_ok = ok
        self.decoder.reset_sequence()
        self._last_applied_seq = None  # decision 2: the first TARGETS after HELLO applies
        caps = c.Capability.POSITION_FEEDBACK if self.position_feedback else c.Capability(0)
        if self.servos.imu() is not None:
            caps |= c.Capability.IMU
        if self.battery_voltage is not None:
            caps |= c.Capability.BATTERY
        return m.HelloReply(
            version=self.protocol_version,
            joint_count=self.joint_count,
            capabilities=int(caps),
            firmware_major=FIRMWARE_VERSION[0],
            firmware_minor=FIRMWARE_VERSION[1],
            state=int(self.state),  # after handling the HELLO (decision 8)
        )

    def _on_targets(self, seq: int, msg: m.Targets, now: float) -> None:
        if not self.handshake_ok or self.state not in _DRIVING:
            self.counts["targets_ignored"] += 1
            return
        last = self._last_applied_seq
        if last is not None and Defect.SEQ not in self.defects:
            d = (seq - last) & 0xFFFF
            if d == 0:
                self.counts["duplicates"] += 1
                return
            if d >= 0x8000:
                self.counts["late"] += 1
                return
        self._last_applied_seq = seq
        target = msg.q_rad
        clamped = np.clip(target, self.lower, self.upper)
        if np.any(clamped != target):
            self._events |= Fault.TARGET_CLAMPED
            self.counts["targets_clamped"] += 1
        dt = max(now - self._last_target_time, MIN_SPEED_DT)
        if np.any(np.abs(clamped - self._target) > SPEED_CHECK_SLACK * self.max_speed * dt):
            self._events |= Fault.SPEED_LIMITED
            self.counts["speed_flags"] += 1
        self._target = clamped
        self._last_target_time = now
        self.last_target_seq = seq
        self.applied_targets.append((seq, msg.q))
        if self.streaming_since is None:
            self.streaming_since = now
        if self.state == State.HOLD:
            self._set_state(State.ARMED, now)

    def _command(self, msg: m.Message, now: float) -> ErrorCode:
        E = ErrorCode
        state = self.state
        if isinstance(msg, m.Estop):
            self._torque_off()
            self._set_state(State.ESTOP, now)
            return E.OK
        if isinstance(msg, m.ClearEstop):
            if state == State.FAULT and self.conditions & c.FAULT_STATE_CAUSES:
                return E.FAULT_ACTIVE
            if state in (State.ESTOP, State.FAULT):
                self._set_state(State.IDLE, now)
            return E.OK
        if isinstance(msg, m.Arm):
            if state == State.ESTOP:
                return E.ESTOP_LATCHED
            if state == State.FAULT:
                return E.FAULT_ACTIVE
            if not self.limits_set:
                return E.NOT_CONFIGURED
            if state in _DRIVING:
                return E.OK  # a retransmission is harmless
            seed = np.clip(self.servos.q, self.lower, self.upper)  # from the measured pose
            self.setpoint, self._target = seed.copy(), seed.copy()
            self._last_target_time = now
            self._parking = False
            self.torque = True
            self._set_state(State.ARMED, now)
            self.streaming_since = None
            return E.OK
        if isinstance(msg, m.Disarm):
            if state == State.ESTOP:
                return E.ESTOP_LATCHED
            if state in (State.ARMED, State.HOLD, State.LIMP):
                self._disarm(now)
            return E.OK
        if isinstance(msg, m.Configure):
            if state in _DRIVING:
                return E.BAD_STATE  # no reconfiguration while driving
            return self._configure(msg)
        if isinstance(msg, m.SetLimits):
            lower, upper, speed = msg.lower_rad, msg.upper_rad, msg.max_speed_rad_s
            if not np.all(lower < upper) or not np.all(speed > 0):
                return E.INVALID_VALUE
            if state in _DRIVING and not self._holds_within(lower, upper):
                return E.BAD_STATE  # section 5.6: new limits never clamp the held pose
            self.lower, self.upper, self.max_speed = lower, upper, speed
            self.limits_set = True
            return E.OK
        if isinstance(msg, m.SetRest):  # in every state (section 5.6): used only to park
            rest = decode_angles(msg.q)
            if self.limits_set and not np.all((rest >= self.lower) & (rest <= self.upper)):
                return E.INVALID_VALUE
            self.rest = rest
            return E.OK
        return E.UNKNOWN_TYPE

    def _holds_within(self, lower: np.ndarray, upper: np.ndarray) -> bool:
        """The current target and setpoint (so the whole slew between them) lie within
        [lower, upper], give or take half a count (float rounding of the slew): limits changed
        while driving would clamp nothing (section 5.6)."""
        tol = HOLD_TOLERANCE
        return all(
            bool(np.all((q >= lower - tol) & (q <= upper + tol)))
            for q in (self._target, self.setpoint)
        )

    def _configure(self, msg: m.Configure) -> ErrorCode:
        if not (
            10 <= msg.hold_timeout_ms <= 1000
            and msg.limp_timeout_ms <= 10000
            and 1 <= msg.telemetry_rate_hz <= 1000
            and 100 <= msg.park_timeout_ms <= 60000
        ):
            return ErrorCode.INVALID_VALUE
        self.hold_timeout = msg.hold_timeout_ms * 1e-3
        self.limp_timeout = msg.limp_timeout_ms * 1e-3
        self.telemetry_period = 1.0 / msg.telemetry_rate_hz
        self.park_speed = msg.park_speed_mrad_s * 1e-3
        self.park_timeout = msg.park_timeout_ms * 1e-3
        return ErrorCode.OK

    def _disarm(self, now: float) -> None:
        self._set_state(State.IDLE, now)
        self._start_parking(now)

    def _start_parking(self, now: float) -> None:
        if self.torque and self.rest is not None and self.park_speed > 0:
            self._parking = True
            self._park_started = now
        else:
            self._torque_off()

    def _torque_off(self) -> None:
        self.torque = False
        self._parking = False

    # -- telemetry ---------------------------------------------------------------------------

    def _us(self, now: float) -> int:
        return int((now - self._t0) * 1e6) & 0xFFFFFFFF

    def telemetry(self, now: float) -> m.Telemetry:
        """A TELEMETRY frame of the state now; reports (and clears) the pending events."""
        flags = TelemetryFlag(0)
        if self.torque:
            flags |= TelemetryFlag.TORQUE_ON
        if self.limits_set:
            flags |= TelemetryFlag.LIMITS_SET
        if self.rest is not None:
            flags |= TelemetryFlag.REST_SET
        battery_mv = 0
        if self.battery_voltage is not None:
            flags |= TelemetryFlag.BATTERY_VALID
            battery_mv = round(self.battery_voltage * 1000)
            if self.battery_voltage < LOW_BATTERY_V:
                self.conditions |= Fault.LOW_BATTERY
        q = self.servos.q if self.position_feedback else self.setpoint
        if not self.position_feedback:
            flags |= TelemetryFlag.Q_ESTIMATED
        # Decision 10: without a (working) IMU, identity, zeros, and IMU_VALID cleared.
        quat, gyro, accel = (16384, 0, 0, 0), (0, 0, 0), (0, 0, 0)
        reading = self.servos.imu()
        if reading is not None and not self.conditions & Fault.IMU_ERROR:
            flags |= TelemetryFlag.IMU_VALID
            quat = _counts(reading[0] * 16384)
            gyro, accel = _counts(reading[1] / GYRO_LSB), _counts(reading[2] / ACCEL_LSB)
        faults = self.conditions | self._events
        self._events = Fault(0)
        return m.Telemetry(
            state=int(self.state),
            flags=int(flags),
            faults=int(faults),
            last_target_seq=self.last_target_seq,
            mcu_time_us=self._us(now),
            battery_mv=battery_mv,
            rx_errors=self.rx_errors & 0xFFFF,
            q=encode_angles(np.clip(q, -MAX_ANGLE, MAX_ANGLE)),
            imu_quat=quat,
            imu_gyro=gyro,
            imu_accel=accel,
        )


def _counts(values: np.ndarray) -> tuple[int, ...]:
    return tuple(int(v) for v in np.clip(np.rint(values), -32767, 32767))
