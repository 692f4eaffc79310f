"""An emulated microcontroller speaking gaitlab's serial protocol on a pseudo-terminal.

:class:`FirmwareEmulator` implements ``serial_protocol.md`` as a firmware would: handshake,
arm/disarm, the e-stop latch, the command watchdog (HOLD, then LIMP), joint and speed limits
with fault flags, parking at the rest pose, telemetry at the configured rate. Its servos track
their setpoints with a first-order lag capped at a realistic speed; optionally the "body" is a
PyBullet simulation (:class:`~gaitlab.backends.pybullet_backend.PyBulletBackend`) and the
telemetry reports the simulated joints and IMU.

The pty is created with :func:`os.openpty` and both ends are put in raw mode at once (a new pty
echoes and rewrites newlines). The host opens :attr:`FirmwareEmulator.device`. A pty moves bytes
at memory speed whatever the baud rate, so the wire time of a real UART is emulated explicitly
when ``baud`` is given. Link faults (dropped or corrupted bytes in either direction, a stall, the
device disappearing) can be injected at any time from another thread.

The firmware loop runs in one thread, waking on incoming bytes and at ``tick_rate``.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import select
import signal
import sys
import threading
import time
import tty
from collections import deque
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from gaitlab.backends import protocol as p
from gaitlab.backends.calibration import REST_HEIGHT_FRACTION, Calibration, default_calibration
from gaitlab.backends.protocol import Fault, State, TelemetryFlag
from gaitlab.errors import GaitlabError
from gaitlab.robot.model import RobotModel

__all__ = [
    "DEFAULT_SERVO_SPEED",
    "DEFAULT_SERVO_TIME_CONSTANT",
    "EmulatorError",
    "FirmwareEmulator",
    "main_emulate",
]

DEFAULT_SERVO_SPEED = 7.0
"""Emulated servo top speed [rad/s] (0.15 s per 60 degrees, a typical digital servo)."""

DEFAULT_SERVO_TIME_CONSTANT = 0.015
"""Emulated servo tracking time constant [s]."""

DEFAULT_TICK_RATE = 1000.0
"""Firmware control loop rate [Hz] (without a physical body)."""

SPEED_CHECK_SLACK = 2.0
"""A target is flagged SPEED_LIMITED when it moved more than this times max_speed x dt."""

PARK_TOLERANCE = 0.01
"""Parking is done when every servo is within this [rad] of the rest pose."""

FIRMWARE_VERSION = (0, 1)

BITS_PER_BYTE = 10
"""UART 8N1: start bit, 8 data bits, stop bit."""


class EmulatorError(GaitlabError):
    """The emulator cannot start (pty, options) or was used wrongly."""


class _Wire:
    """Emulated wire time: bytes become available when their last bit has been sent."""

    def __init__(self, baud: float | None) -> None:
        self.seconds_per_byte = BITS_PER_BYTE / baud if baud else 0.0
        self._free_at = 0.0
        self._chunks: deque[tuple[float, bytes]] = deque()

    def push(self, data: bytes, now: float) -> None:
        if not data:
            return
        start = max(now, self._free_at)
        self._free_at = start + len(data) * self.seconds_per_byte
        self._chunks.append((self._free_at, data))

    def pop_ready(self, now: float) -> bytes:
        out = bytearray()
        while self._chunks and self._chunks[0][0] <= now:
            out += self._chunks.popleft()[1]
        return bytes(out)

    def next_time(self) -> float | None:
        return self._chunks[0][0] if self._chunks else None


class _ByteFaults:
    """Drops or corrupts a fraction of the bytes going one way."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.drop = 0.0
        self.corrupt = 0.0
        self.dropped = 0
        self.corrupted = 0

    def apply(self, data: bytes) -> bytes:
        if not data or (self.drop <= 0 and self.corrupt <= 0):
            return data
        arr = np.frombuffer(data, dtype=np.uint8).copy()
        if self.corrupt > 0:
            hit = self.rng.random(arr.size) < self.corrupt
            n = int(hit.sum())
            if n:
                arr[hit] ^= self.rng.integers(1, 256, size=n, dtype=np.uint8)
                self.corrupted += n
        if self.drop > 0:
            keep = self.rng.random(arr.size) >= self.drop
            self.dropped += int(arr.size - keep.sum())
            arr = arr[keep]
        return arr.tobytes()


def _fraction(name: str, value: float) -> float:
    value = float(value)
    if not (0.0 <= value <= 1.0):
        raise EmulatorError(f"{name}: must be a fraction in [0, 1], got {value}")
    return value


class FirmwareEmulator:
    """A microcontroller running gaitlab's firmware protocol, on a pty.

    Args:
        model: the robot (joint count and order, default calibration, physical body).
        calibration: maps the firmware's servo angles to URDF angles for the physical body and
            the default start pose; by default :func:`default_calibration`.
        protocol_version: the version announced in HELLO_REPLY (another one lets a test check
            that the host refuses it).
        joint_count: the joint count announced in HELLO_REPLY.
        baud: emulate the wire time of this baud rate (8N1) in both directions; None: pty speed.
        telemetry_rate: telemetry rate [Hz] until the host configures one.
        servo_speed: servo top speed [rad/s].
        servo_time_constant: servo tracking time constant [s].
        tick_rate: firmware loop rate [Hz] (the physical body steps at its own dt).
        physics: simulate the body with PyBullet (telemetry measures the simulated joints and
            IMU; "torque off" is approximated by holding the measured pose).
        imu: report an IMU (default: with ``physics``).
        battery_voltage: reported battery voltage [V], or None for no battery sensing.
        position_feedback: the servos report their position; without, telemetry reports the
            setpoint with the Q_ESTIMATED flag.
        initial_pose: (4, 3) URDF angles at boot [rad] (default: the calibration's rest pose).
        drop: fraction of bytes dropped, both directions.
        corrupt: fraction of bytes corrupted (xor with a random non-zero byte), both directions.
        seed: seed of the fault injection.
    """

    def __init__(
        self,
        model: RobotModel,
        *,
        calibration: Calibration | None = None,
        protocol_version: int = p.PROTOCOL_VERSION,
        joint_count: int = p.NUM_JOINTS,
        baud: float | None = None,
        telemetry_rate: float = 100.0,
        servo_speed: float = DEFAULT_SERVO_SPEED,
        servo_time_constant: float = DEFAULT_SERVO_TIME_CONSTANT,
        tick_rate: float = DEFAULT_TICK_RATE,
        physics: bool = False,
        imu: bool | None = None,
        battery_voltage: float | None = 12.3,
        position_feedback: bool = True,
        initial_pose: np.ndarray | None = None,
        drop: float = 0.0,
        corrupt: float = 0.0,
        seed: int | None = None,
    ) -> None:
        for name, value in (
            ("telemetry_rate", telemetry_rate),
            ("servo_speed", servo_speed),
            ("servo_time_constant", servo_time_constant),
            ("tick_rate", tick_rate),
        ):
            if not (math.isfinite(value) and value > 0):
                raise EmulatorError(f"{name}: must be positive, got {value}")
        if baud is not None and not (math.isfinite(baud) and baud > 0):
            raise EmulatorError(f"baud: must be positive, got {baud}")
        self.model = model
        self.calibration = calibration or default_calibration(model)
        self.protocol_version = int(protocol_version)
        self.joint_count = int(joint_count)
        self.baud = baud
        self.servo_speed = float(servo_speed)
        self.servo_time_constant = float(servo_time_constant)
        self.physics = bool(physics)
        self.imu = self.physics if imu is None else bool(imu)
        self.battery_voltage = battery_voltage
        self.position_feedback = bool(position_feedback)
        self._default_telemetry_rate = float(telemetry_rate)
        self._tick_dt = 1.0 / float(tick_rate)
        pose = self.calibration.rest if initial_pose is None else np.asarray(initial_pose, float)
        self._initial_servo = self.calibration.urdf_to_servo(pose).ravel().copy()

        rng = np.random.default_rng(seed)
        self._rx_faults = _ByteFaults(rng)
        self._tx_faults = _ByteFaults(rng)
        self.set_link_faults(drop=drop, corrupt=corrupt)

        self._lock = threading.RLock()
        self._thread: threading.Thread | None = None
        self._stop_requested = False
        self._disappear_requested = False
        self._stall_until = 0.0
        self._master: int | None = None
        self._slave: int | None = None
        self._wake_r, self._wake_w = -1, -1
        self.device = ""
        """Path of the pty's slave end: open it as the serial port."""
        self._sim: Any = None
        self._t0 = time.monotonic()

        self.applied_targets: deque[tuple[int, tuple[int, ...]]] = deque(maxlen=200_000)
        """(seq, raw int16 targets) of every TARGETS frame the firmware applied, as received."""
        self.state_log: list[tuple[float, State]] = []
        """(monotonic time [s], state) at every state change."""
        self._boot()

    # -- firmware state ----------------------------------------------------------------------

    def _boot(self) -> None:
        self._state = State.BOOT
        self.state_log.append((time.monotonic(), State.BOOT))
        self._handshake_ok = False
        self._torque = False
        self._parking = False
        self._park_started = 0.0
        self._conditions = Fault(0)
        self._events = Fault(0)
        self._hold_ms, self._limp_ms = 100, 1000
        self._park_speed, self._park_timeout = 0.5, 3.0
        self._telemetry_period = 1.0 / self._default_telemetry_rate
        n = p.NUM_JOINTS
        self._limits_set = False
        self._lower = np.full(n, -p.MAX_ANGLE)
        self._upper = np.full(n, p.MAX_ANGLE)
        self._max_speed = np.full(n, 1.0)
        self._rest: np.ndarray | None = None
        self._q = self._initial_servo.copy()
        self._setpoint = self._q.copy()
        self._target = self._q.copy()
        self._last_target_time = 0.0
        self._last_target_seq = 0
        self._last_target_frame_seq: int | None = None
        self._hold_started = 0.0
        self._tx_seq = 0
        self._decoder = p.FrameDecoder(on_malformed=self._on_malformed)
        self._rejected_seen = 0
        self._rx_wire = _Wire(self.baud)
        self._tx_wire = _Wire(self.baud)
        self._next_telemetry = 0.0
        self._counts = {
            "frames_sent": 0,
            "telemetry_sent": 0,
            "targets_ignored": 0,
            "targets_clamped": 0,
            "speed_flags": 0,
            "tx_overflow_bytes": 0,
        }
        self._gyro = np.zeros(3)
        self._quat = np.array([1.0, 0.0, 0.0, 0.0])
        self._set_state(State.IDLE)

    def _set_state(self, state: State) -> None:
        if state != self._state:
            self._state = state
            self.state_log.append((time.monotonic(), state))

    @property
    def state(self) -> State:
        """The firmware state."""
        return self._state

    @property
    def torque_on(self) -> bool:
        """The servos are driven."""
        return self._torque

    @property
    def handshake_ok(self) -> bool:
        return self._handshake_ok

    @property
    def limits_set(self) -> bool:
        """SET_LIMITS was accepted since boot."""
        return self._limits_set

    @property
    def q_servo(self) -> np.ndarray:
        """(12,) measured servo angles [rad]."""
        return self._q.copy()

    @property
    def q_urdf(self) -> np.ndarray:
        """(4, 3) measured joint angles in URDF terms [rad]."""
        return self.calibration.servo_to_urdf(self._q.reshape(4, 3))

    @property
    def setpoint_servo(self) -> np.ndarray:
        """(12,) the servo setpoints [rad] (after limits and slew)."""
        return self._setpoint.copy()

    @property
    def limits(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(lower, upper [rad], max_speed [rad/s]) as configured, servo side, (12,) each."""
        return self._lower.copy(), self._upper.copy(), self._max_speed.copy()

    @property
    def config(self) -> dict[str, float]:
        """The watchdog and telemetry settings in force."""
        return {
            "hold_timeout_ms": self._hold_ms,
            "limp_timeout_ms": self._limp_ms,
            "telemetry_rate_hz": 1.0 / self._telemetry_period,
            "park_speed": self._park_speed,
            "park_timeout": self._park_timeout,
        }

    @property
    def stats(self) -> dict[str, float]:
        """Emulator counters (frames, injected faults, decoder statistics)."""
        d = self._decoder.stats
        return {
            **self._counts,
            "rx_frames_ok": d.frames_ok,
            "rx_crc_errors": d.crc_errors,
            "rx_framing_errors": d.framing_errors,
            "rx_malformed": d.malformed,
            "rx_dropped": d.dropped,
            "targets_applied": len(self.applied_targets),
            "bytes_dropped_in": self._rx_faults.dropped,
            "bytes_corrupted_in": self._rx_faults.corrupted,
            "bytes_dropped_out": self._tx_faults.dropped,
            "bytes_corrupted_out": self._tx_faults.corrupted,
        }

    # -- lifecycle ---------------------------------------------------------------------------

    def start(self) -> FirmwareEmulator:
        """Create the pty (both ends raw), boot, and run the firmware loop in a thread."""
        if self._thread is not None:
            raise EmulatorError("the emulator is already running")
        if self.physics and self._sim is None:
            self._start_physics()
        master, slave = os.openpty()
        tty.setraw(master)
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self.device = os.ttyname(slave)
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_w, False)
        self._stop_requested = False
        self._disappear_requested = False
        self._thread = threading.Thread(target=self._run, name="gaitlab-emulator", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the loop and close the pty (the host sees the device vanish). Idempotent."""
        self._stop_requested = True
        self._join()
        if self._sim is not None:
            self._sim.close()
            self._sim = None

    def disappear(self) -> None:
        """Close the emulator's end of the pty, like unplugging the USB cable."""
        self._disappear_requested = True
        self._join()

    def reboot(self) -> None:
        """Restart the firmware (as after a brownout): BOOT -> IDLE, no handshake, defaults."""
        with self._lock:
            self._boot()

    def stall(self, seconds: float) -> None:
        """Hang the firmware for ``seconds``: it reads, writes and computes nothing meanwhile
        (the host can still write into the pty: an unresponsive device, not a missing one)."""
        self._stall_until = time.monotonic() + float(seconds)
        self._wake()

    def resume(self) -> None:
        """End a :meth:`stall` now; the firmware then reads what the host wrote meanwhile."""
        self._stall_until = 0.0
        self._wake()

    @property
    def stalled(self) -> bool:
        return time.monotonic() < self._stall_until

    def set_link_faults(
        self,
        *,
        drop: float | None = None,
        corrupt: float | None = None,
        drop_in: float | None = None,
        drop_out: float | None = None,
        corrupt_in: float | None = None,
        corrupt_out: float | None = None,
    ) -> None:
        """Fractions of bytes to drop / corrupt; ``*_in`` from the host, ``*_out`` to it;
        ``drop`` and ``corrupt`` set both directions. None leaves a setting unchanged."""
        for value, fault, attr in (
            (drop, (self._rx_faults, self._tx_faults), "drop"),
            (corrupt, (self._rx_faults, self._tx_faults), "corrupt"),
            (drop_in, (self._rx_faults,), "drop"),
            (drop_out, (self._tx_faults,), "drop"),
            (corrupt_in, (self._rx_faults,), "corrupt"),
            (corrupt_out, (self._tx_faults,), "corrupt"),
        ):
            if value is not None:
                for f in fault:
                    setattr(f, attr, _fraction(attr, value))

    def inject_fault(self, fault: Fault, active: bool = True) -> None:
        """Raise or clear a fault condition (OVER_TEMPERATURE and SERVO_ERROR enter FAULT)."""
        with self._lock:
            if active:
                self._conditions |= fault
                if fault & p.FAULT_STATE_CAUSES and self._state != State.ESTOP:
                    self._torque_off()
                    self._set_state(State.FAULT)
            else:
                self._conditions &= ~fault

    def wait_for(self, predicate: Callable[[FirmwareEmulator], bool], timeout: float) -> bool:
        """Poll ``predicate(self)`` every millisecond until true or ``timeout`` [s] passes."""
        deadline = time.monotonic() + timeout
        while True:
            if predicate(self):
                return True
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            time.sleep(min(1e-3, remaining))

    def __enter__(self) -> FirmwareEmulator:
        return self.start() if self._thread is None else self

    def __exit__(self, *_exc: object) -> None:
        self.stop()

    def _join(self) -> None:
        self._wake()
        thread, self._thread = self._thread, None
        if thread is not None and thread is not threading.current_thread():
            thread.join(2.0)
        self._close_fds()

    def _wake(self) -> None:
        if self._wake_w >= 0:
            with contextlib.suppress(OSError):
                os.write(self._wake_w, b"x")

    def _close_fds(self) -> None:
        for name in ("_master", "_slave"):
            fd = getattr(self, name)
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
                setattr(self, name, None)
        for name in ("_wake_r", "_wake_w"):
            fd = getattr(self, name)
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
                setattr(self, name, -1)

    def _start_physics(self) -> None:
        from gaitlab.backends.pybullet_backend import PyBulletBackend

        self._sim = PyBulletBackend(self.model)
        height = REST_HEIGHT_FRACTION * self.model.nominal_body_height
        q = self.calibration.servo_to_urdf(self._initial_servo.reshape(4, 3))
        state = self._sim.reset(q, base_height=height)
        self._q = self.calibration.urdf_to_servo(state.q).ravel()
        self._setpoint = self._q.copy()
        self._target = self._q.copy()

    # -- the loop ----------------------------------------------------------------------------

    def _run(self) -> None:
        master = self._master
        assert master is not None
        clock = time.monotonic
        tick_dt = self._sim.dt if self._sim is not None else self._tick_dt
        last_tick = clock()
        next_tick = last_tick + tick_dt
        while not (self._stop_requested or self._disappear_requested):
            now = clock()
            if now < self._stall_until:
                self._sleep_while_stalled()
                last_tick = clock()  # a hung MCU's clock keeps running; its loop does not
                next_tick = last_tick
                continue
            deadline = next_tick
            for t in (self._rx_wire.next_time(), self._tx_wire.next_time()):
                if t is not None:
                    deadline = min(deadline, t)
            timeout = max(0.0, deadline - now)
            try:
                ready, _, _ = select.select([master, self._wake_r], [], [], timeout)
            except (OSError, ValueError):
                break
            if self._wake_r in ready:
                with contextlib.suppress(OSError):
                    os.read(self._wake_r, 4096)
            now = clock()
            if master in ready:
                try:
                    data = os.read(master, 4096)
                except BlockingIOError:
                    data = b""
                except OSError:
                    data = b""  # EIO while no one has the slave open: nothing to read
                    time.sleep(tick_dt)
                self._rx_wire.push(self._rx_faults.apply(data), now)
            incoming = self._rx_wire.pop_ready(now)
            with self._lock:
                if incoming:
                    for frame in self._decoder.feed_frames(incoming):
                        self._handle(frame, now)
                    self._note_rx_errors()
                if now >= next_tick:
                    self._tick(now, min(now - last_tick, 5 * tick_dt))
                    last_tick = now
                    next_tick += tick_dt
                    if next_tick < now - 5 * tick_dt:
                        next_tick = now + tick_dt
                if self._handshake_ok and now >= self._next_telemetry:
                    self._send(self._telemetry(now), now)
                    self._counts["telemetry_sent"] += 1
                    self._next_telemetry = max(self._next_telemetry + self._telemetry_period, now)
            self._flush(clock())
        if self._disappear_requested or self._stop_requested:
            self._close_fds()

    def _sleep_while_stalled(self) -> None:
        while not (self._stop_requested or self._disappear_requested):
            remaining = self._stall_until - time.monotonic()  # re-read: resume() ends it early
            if remaining <= 0:
                return
            with contextlib.suppress(OSError, ValueError):
                ready, _, _ = select.select([self._wake_r], [], [], remaining)
                if ready:
                    os.read(self._wake_r, 4096)

    def _send(self, msg: p.Message, now: float) -> None:
        frame = p.encode_frame(msg, self._tx_seq)
        self._tx_seq = (self._tx_seq + 1) & 0xFFFF
        self._counts["frames_sent"] += 1
        self._tx_wire.push(self._tx_faults.apply(frame), now)

    def _flush(self, now: float) -> None:
        data = self._tx_wire.pop_ready(now)
        if not data or self._master is None:
            return
        try:
            written = os.write(self._master, data)
        except BlockingIOError:
            written = 0
        except OSError:
            return
        # Nobody reads (host gone or hung): a UART drops what it cannot send.
        self._counts["tx_overflow_bytes"] += len(data) - written

    def _mcu_time_us(self, now: float) -> int:
        return int((now - self._t0) * 1e6) & 0xFFFFFFFF

    # -- messages ----------------------------------------------------------------------------

    def _on_malformed(self, type_id: int, seq: int, reason: str) -> None:
        """A frame with a good CRC that is no valid message: answer why (section 2)."""
        if type_id in (p.Targets.TYPE, p.Heartbeat.TYPE, p.Hello.TYPE):
            return  # never acknowledged
        cls = p.MESSAGE_TYPES.get(type_id)
        if cls is None:
            code = p.ErrorCode.UNKNOWN_TYPE
        elif f"expected {cls.payload_size()}" in reason:
            code = p.ErrorCode.BAD_LENGTH
        else:
            code = p.ErrorCode.INVALID_VALUE  # e.g. -32768 in a rest pose
        self._send(p.Ack(acked_type=type_id, acked_seq=seq, code=code), time.monotonic())

    def _note_rx_errors(self) -> None:
        d = self._decoder.stats
        if d.rejected != self._rejected_seen:
            self._events |= Fault.RX_ERROR
            self._rejected_seen = d.rejected

    def _handle(self, frame: p.Frame, now: float) -> None:
        msg = frame.message
        if msg.DIRECTION is not p.Direction.HOST_TO_MCU:
            return
        if isinstance(msg, p.Hello):
            self._on_hello(msg)
        elif isinstance(msg, p.Heartbeat):
            reply = p.HeartbeatReply(
                host_time_us=msg.host_time_us, mcu_time_us=self._mcu_time_us(now)
            )
            self._send(reply, now)
        elif isinstance(msg, p.Targets):
            self._on_targets(frame, msg, now)
        else:
            allowed = self._handshake_ok or isinstance(msg, p.Estop)  # e-stop: always
            code = self._command(msg, now) if allowed else p.ErrorCode.NO_HANDSHAKE
            self._send(p.Ack(acked_type=msg.TYPE, acked_seq=frame.seq, code=code), now)

    def _on_hello(self, msg: p.Hello) -> None:
        ok = msg.version == self.protocol_version and msg.joint_count == self.joint_count
        if self._state in (State.ARMED, State.HOLD):
            self._disarm(time.monotonic())  # a new session never inherits an armed robot
        self._handshake_ok = ok
        self._decoder.reset_sequence()
        self._last_target_frame_seq = None
        caps = p.Capability.POSITION_FEEDBACK if self.position_feedback else p.Capability(0)
        if self.imu:
            caps |= p.Capability.IMU
        if self.battery_voltage is not None:
            caps |= p.Capability.BATTERY
        reply = p.HelloReply(
            version=self.protocol_version,
            joint_count=self.joint_count,
            capabilities=int(caps),
            firmware_major=FIRMWARE_VERSION[0],
            firmware_minor=FIRMWARE_VERSION[1],
            state=int(self._state),
        )
        self._send(reply, time.monotonic())

    def _on_targets(self, frame: p.Frame, msg: p.Targets, now: float) -> None:
        if not self._handshake_ok or self._state not in (State.ARMED, State.HOLD):
            self._counts["targets_ignored"] += 1
            return
        last = self._last_target_frame_seq
        if last is not None and ((frame.seq - last) & 0xFFFF) >= 0x8000:
            self._counts["targets_ignored"] += 1  # older than one already applied
            return
        self._last_target_frame_seq = frame.seq
        target = msg.q_rad
        clamped = np.clip(target, self._lower, self._upper)
        if np.any(clamped != target):
            self._events |= Fault.TARGET_CLAMPED
            self._counts["targets_clamped"] += 1
        dt = max(now - self._last_target_time, 1.0 / 300.0)
        allowed = SPEED_CHECK_SLACK * self._max_speed * dt + 2 * p.ANGLE_LSB
        if np.any(np.abs(clamped - self._target) > allowed):
            self._events |= Fault.SPEED_LIMITED
            self._counts["speed_flags"] += 1
        self._target = clamped
        self._last_target_time = now
        self._last_target_seq = frame.seq
        self.applied_targets.append((frame.seq, msg.q))
        if self._state == State.HOLD:
            self._set_state(State.ARMED)

    def _command(self, msg: p.Message, now: float) -> p.ErrorCode:
        E = p.ErrorCode
        state = self._state
        if isinstance(msg, p.Estop):
            self._torque_off()
            self._set_state(State.ESTOP)
            return E.OK
        if isinstance(msg, p.ClearEstop):
            if state == State.ESTOP:
                self._set_state(State.IDLE)
            elif state == State.FAULT:
                if self._conditions & p.FAULT_STATE_CAUSES:
                    return E.FAULT_ACTIVE
                self._set_state(State.IDLE)
            return E.OK
        if isinstance(msg, p.Arm):
            if state == State.ESTOP:
                return E.ESTOP_LATCHED
            if state == State.FAULT:
                return E.FAULT_ACTIVE
            if not self._limits_set:
                return E.NOT_CONFIGURED
            if state in (State.ARMED, State.HOLD):
                return E.OK
            # Start from the measured pose: no jump.
            seed = np.clip(self._q, self._lower, self._upper)
            self._setpoint = seed.copy()
            self._target = seed.copy()
            self._last_target_time = now
            self._last_target_frame_seq = None
            self._parking = False
            self._torque = True
            self._set_state(State.ARMED)
            return E.OK
        if isinstance(msg, p.Disarm):
            if state == State.ESTOP:
                return E.ESTOP_LATCHED
            if state in (State.ARMED, State.HOLD, State.LIMP):
                self._disarm(now)
            return E.OK
        if state in (State.ARMED, State.HOLD):
            return E.BAD_STATE  # no reconfiguration while driving
        if isinstance(msg, p.Configure):
            return self._configure(msg)
        if isinstance(msg, p.SetLimits):
            lower, upper, speed = msg.lower_rad, msg.upper_rad, msg.max_speed_rad_s
            if not np.all(lower < upper) or not np.all(speed > 0):
                return E.INVALID_VALUE
            self._lower, self._upper, self._max_speed = lower, upper, speed
            self._limits_set = True
            return E.OK
        if isinstance(msg, p.SetRest):
            rest = p.decode_angles(msg.q)
            if self._limits_set and not np.all((rest >= self._lower) & (rest <= self._upper)):
                return E.INVALID_VALUE
            self._rest = rest
            return E.OK
        return E.UNKNOWN_TYPE

    def _configure(self, msg: p.Configure) -> p.ErrorCode:
        if not (
            10 <= msg.hold_timeout_ms <= 1000
            and msg.limp_timeout_ms <= 10000
            and 1 <= msg.telemetry_rate_hz <= 1000
            and 100 <= msg.park_timeout_ms <= 60000
        ):
            return p.ErrorCode.INVALID_VALUE
        self._hold_ms, self._limp_ms = msg.hold_timeout_ms, msg.limp_timeout_ms
        self._telemetry_period = 1.0 / msg.telemetry_rate_hz
        self._park_speed = msg.park_speed_mrad_s * 1e-3
        self._park_timeout = msg.park_timeout_ms * 1e-3
        return p.ErrorCode.OK

    def _disarm(self, now: float) -> None:
        self._set_state(State.IDLE)
        self._start_parking(now)

    def _start_parking(self, now: float) -> None:
        if self._torque and self._rest is not None and self._park_speed > 0:
            self._parking = True
            self._park_started = now
        else:
            self._torque_off()

    def _torque_off(self) -> None:
        self._torque = False
        self._parking = False

    # -- control tick ------------------------------------------------------------------------

    def _tick(self, now: float, dt: float) -> None:
        state = self._state
        if state == State.ARMED and now - self._last_target_time > self._hold_ms * 1e-3:
            self._set_state(State.HOLD)
            self._hold_started = now
            self._events |= Fault.WATCHDOG
        elif state == State.HOLD and now - self._hold_started > self._limp_ms * 1e-3:
            self._set_state(State.LIMP)
            self._events |= Fault.WATCHDOG
            self._start_parking(now)
        if self._state in (State.ARMED, State.HOLD):
            step = self._max_speed * dt
            self._setpoint += np.clip(self._target - self._setpoint, -step, step)
        elif self._parking:
            assert self._rest is not None
            step = self._park_speed * dt
            self._setpoint += np.clip(self._rest - self._setpoint, -step, step)
            done = np.max(np.abs(self._rest - self._q)) < PARK_TOLERANCE
            if done or now - self._park_started > self._park_timeout:
                self._torque_off()
        if self._sim is not None:
            self._step_physics()
        elif self._torque:
            alpha = 1.0 - math.exp(-dt / self.servo_time_constant)
            step = self.servo_speed * dt
            self._q += np.clip((self._setpoint - self._q) * alpha, -step, step)
        if not self._torque:
            self._setpoint = self._q.copy()  # an unpowered servo's setpoint follows its shaft

    def _step_physics(self) -> None:
        cal = self.calibration
        command = self._setpoint if self._torque else self._q
        state = self._sim.step(cal.servo_to_urdf(command.reshape(4, 3)))
        self._q = cal.urdf_to_servo(state.q).ravel()
        self._quat = np.asarray(state.base_orientation, dtype=float)
        self._gyro = _world_to_body(self._quat, np.asarray(state.base_angular_velocity))

    def _telemetry(self, now: float) -> p.Telemetry:
        flags = TelemetryFlag(0)
        if self._torque:
            flags |= TelemetryFlag.TORQUE_ON
        if self._limits_set:
            flags |= TelemetryFlag.LIMITS_SET
        if self._rest is not None:
            flags |= TelemetryFlag.REST_SET
        battery_mv = 0
        if self.battery_voltage is not None:
            flags |= TelemetryFlag.BATTERY_VALID
            battery_mv = int(round(self.battery_voltage * 1000))
            if self.battery_voltage < 0.8 * 12.6:
                self._conditions |= Fault.LOW_BATTERY
        q = self._q if self.position_feedback else self._setpoint
        if not self.position_feedback:
            flags |= TelemetryFlag.Q_ESTIMATED
        quat, gyro = (16384, 0, 0, 0), (0, 0, 0)
        if self.imu and not self._conditions & Fault.IMU_ERROR:
            flags |= TelemetryFlag.IMU_VALID
            quat = tuple(int(v) for v in np.clip(np.rint(self._quat * 16384), -32767, 32767))
            gyro = tuple(int(v) for v in np.clip(np.rint(self._gyro / 1e-3), -32767, 32767))
        faults = self._conditions | self._events
        self._events = Fault(0)
        return p.Telemetry(
            state=int(self._state),
            flags=int(flags),
            faults=int(faults),
            last_target_seq=self._last_target_seq,
            mcu_time_us=self._mcu_time_us(now),
            battery_mv=battery_mv,
            rx_errors=self._decoder.stats.rejected & 0xFFFF,
            q=p.encode_angles(np.clip(q, -p.MAX_ANGLE, p.MAX_ANGLE)),
            imu_quat=quat,
            imu_gyro=gyro,
            imu_accel=(0, 0, int(round(9.81 / p.ACCEL_LSB))),
        )


def _world_to_body(wxyz: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate a world-frame vector into the body frame (inverse of the unit quaternion)."""
    w, x, y, z = wxyz
    r = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
    return r.T @ v


@contextlib.contextmanager
def _stdout_to_stderr() -> Iterator[None]:
    """Send everything written to file descriptor 1 (C libraries too) to descriptor 2."""
    sys.stdout.flush()
    try:
        saved = os.dup(1)
    except OSError:  # no usable stdout: nothing to protect
        yield
        return
    try:
        os.dup2(2, 1)
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


def main_emulate(args: argparse.Namespace) -> int:
    """Run an emulator until Ctrl-C or SIGTERM; print the device path as the first stdout line.

    ``args``: ``robot``, ``baud`` (0/None: pty speed), ``telemetry_rate``, ``drop``,
    ``corrupt``, ``physics``, ``seed``.
    """
    from gaitlab.robot.catalog import load_robot

    model = load_robot(args.robot)
    baud = args.baud or None
    emulator = FirmwareEmulator(
        model,
        baud=baud,
        telemetry_rate=args.telemetry_rate,
        drop=args.drop,
        corrupt=args.corrupt,
        physics=args.physics,
        seed=args.seed,
    )
    done = threading.Event()
    previous = signal.signal(signal.SIGTERM, lambda *_: done.set())
    try:
        with _stdout_to_stderr():  # PyBullet prints to the C-level stdout: keep line 1 ours
            emulator.start()
        print(emulator.device, flush=True)
        wire = f"{baud:g} baud wire time" if baud else "pty speed"
        print(
            f"gaitlab: emulating {model.name} firmware (protocol {p.PROTOCOL_VERSION}, {wire}) "
            f"on {emulator.device}; Ctrl-C to stop",
            file=sys.stderr,
            flush=True,
        )
        with contextlib.suppress(KeyboardInterrupt):
            while not done.wait(0.5):
                pass
    finally:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not interrupt this
        emulator.stop()
        signal.signal(signal.SIGTERM, previous)
    s = emulator.stats
    print(
        f"gaitlab: emulator stopped: {s['rx_frames_ok']} frames in, {s['frames_sent']} out, "
        f"{s['targets_applied']} targets applied, {s['rx_crc_errors']} CRC errors",
        file=sys.stderr,
    )
    return 0
