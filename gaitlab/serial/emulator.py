"""The firmware state machine on a pseudo-terminal: an emulated microcontroller to test against.

:class:`FirmwareEmulator` is a thin shell around :class:`~gaitlab.serial.firmware.Firmware`:
it owns the pty (both ends raw at once: a new pty echoes and rewrites newlines), the loop thread
(woken by incoming bytes, else at ``tick_rate``), the emulated wire time of a UART (a pty moves
bytes at memory speed whatever the baud rate), link fault injection (dropped or corrupted bytes,
a hung loop, the device disappearing) and the servos: a first-order lag, or a PyBullet body
whose simulated joints and IMU the telemetry reports.

Each loop iteration follows decision 11: the watchdog runs first; if the loop was stalled, the
bytes already waiting (in the pty and in the emulated wire) are discarded before reading on.
``stall_once`` freezes the loop once, 1.0 s after the first TARGETS applied following an ARM.
"""

from __future__ import annotations

import contextlib
import math
import os
import select
import threading
import time
import tty
from collections import deque
from collections.abc import Callable, Collection
from typing import Any

import numpy as np

from gaitlab.errors import GaitlabError
from gaitlab.realtime import raise_thread_priority
from gaitlab.robot.model import RobotModel
from gaitlab.serial import codes as c
from gaitlab.serial import messages as m
from gaitlab.serial.calibration import REST_HEIGHT_FRACTION, Calibration, default_calibration
from gaitlab.serial.firmware import Defect, Firmware, ImuReading, LagServos
from gaitlab.serial.framing import encode_frame
from gaitlab.serial.units import rotate_world_to_body

__all__ = ["STALL_DELAY", "EmulatorError", "FirmwareEmulator"]

DEFAULT_TICK_RATE = 1000.0
"""Firmware control loop rate [Hz] (without a physical body)."""

STALL_DELAY = 1.0
"""``stall_once`` freezes the loop this long [s] after the first TARGETS following an ARM."""

BITS_PER_BYTE = 10
"""UART 8N1: start bit, 8 data bits, stop bit."""

LOOP_RT_PRIORITY, LOOP_NICENESS = 20, -10
"""The loop thread's CPU priority where allowed: a microcontroller is a CPU of its own, and its
timing (watchdog, telemetry) must not suffer from a busy host on the same cores."""


class EmulatorError(GaitlabError):
    """The emulator cannot start (pty, options) or was used wrongly."""


class _Wire:
    """Emulated wire time: bytes become available when their last bit has been sent."""

    def __init__(self, baud: float | None) -> None:
        self.seconds_per_byte = BITS_PER_BYTE / baud if baud else 0.0
        self._free_at = 0.0
        self._chunks: deque[tuple[float, bytes]] = deque()

    def push(self, data: bytes, now: float) -> None:
        if data:
            start = max(now, self._free_at)
            self._free_at = start + len(data) * self.seconds_per_byte
            self._chunks.append((self._free_at, data))

    def pop_ready(self, now: float) -> bytes:
        out = bytearray()
        while self._chunks and self._chunks[0][0] <= now:
            out += self._chunks.popleft()[1]
        return bytes(out)

    def clear(self) -> None:
        self._chunks.clear()

    def next_time(self) -> float | None:
        return self._chunks[0][0] if self._chunks else None


class _ByteFaults:
    """Drops or corrupts a fraction of the bytes going one way."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.drop = self.corrupt = 0.0
        self.dropped = self.corrupted = 0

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


class _PhysicsServos:
    """The servos of a PyBullet body (telemetry reports its joints and IMU; torque off is
    approximated by holding the measured pose)."""

    def __init__(self, model: RobotModel, calibration: Calibration, q0_servo: np.ndarray) -> None:
        from gaitlab.backends.pybullet_backend import PyBulletBackend

        self.calibration = calibration
        self.sim = PyBulletBackend(model)
        self.dt = self.sim.dt
        state = self.sim.reset(
            calibration.servo_to_urdf(q0_servo.reshape(4, 3)),
            base_height=REST_HEIGHT_FRACTION * model.nominal_body_height,
        )
        self._take(state)

    def _take(self, state: Any) -> None:
        self.q = self.calibration.urdf_to_servo(state.q).ravel()
        quat = np.asarray(state.base_orientation, dtype=float)
        gyro = rotate_world_to_body(quat, state.base_angular_velocity)
        self._imu = (quat, gyro, rotate_world_to_body(quat, np.array([0.0, 0.0, 9.81])))

    def step(self, setpoint: np.ndarray, torque: bool, dt: float) -> None:
        command = setpoint if torque else self.q
        self._take(self.sim.step(self.calibration.servo_to_urdf(command.reshape(4, 3))))

    def imu(self) -> ImuReading | None:
        return self._imu

    def close(self) -> None:
        self.sim.close()


class FirmwareEmulator:
    """A microcontroller running :class:`~gaitlab.serial.firmware.Firmware`, on a pty.

    Args:
        model: the robot (default calibration, physical body).
        calibration: maps servo angles to URDF angles for the body and the start pose.
        protocol_version, joint_count: announced in HELLO_REPLY.
        baud: emulate the wire time of this baud rate (8N1) in both directions; None: pty speed.
        telemetry_rate: telemetry rate [Hz] until the host configures one.
        servo_speed, servo_time_constant: the lag servos' top speed [rad/s] and time constant [s].
        tick_rate: firmware loop rate [Hz] (a physical body steps at its own dt).
        physics: simulate the body with PyBullet (with an IMU).
        battery_voltage: reported battery voltage [V], or None for no battery sensing.
        position_feedback: the servos report their position (else Q_ESTIMATED).
        initial_pose: (4, 3) URDF angles at boot [rad] (default: the calibration's rest pose).
        drop, corrupt: fraction of bytes dropped / corrupted, both directions.
        seed: seed of the fault injection.
        defects: rules the firmware breaks on purpose (:class:`~gaitlab.serial.firmware.Defect`).
        stall_once: freeze the loop once for this long [s], :data:`STALL_DELAY` after the first
            TARGETS following an ARM (0: never).
    """

    def __init__(
        self,
        model: RobotModel,
        *,
        calibration: Calibration | None = None,
        protocol_version: int = c.PROTOCOL_VERSION,
        joint_count: int = c.NUM_JOINTS,
        baud: float | None = None,
        telemetry_rate: float = 100.0,
        servo_speed: float = 7.0,
        servo_time_constant: float = 0.015,
        tick_rate: float = DEFAULT_TICK_RATE,
        physics: bool = False,
        battery_voltage: float | None = 12.3,
        position_feedback: bool = True,
        initial_pose: np.ndarray | None = None,
        drop: float = 0.0,
        corrupt: float = 0.0,
        seed: int | None = None,
        defects: Collection[Defect] = (),
        stall_once: float = 0.0,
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
        if not (math.isfinite(stall_once) and stall_once >= 0):
            raise EmulatorError(f"stall: must be >= 0 s, got {stall_once}")
        self.model = model
        self.calibration = calibration or default_calibration(model)
        self.baud = baud
        pose = self.calibration.rest if initial_pose is None else np.asarray(initial_pose, float)
        q0 = self.calibration.urdf_to_servo(pose).ravel()
        self._physics = _PhysicsServos(model, self.calibration, q0) if physics else None
        servos = self._physics or LagServos(q0, speed=servo_speed, tau=servo_time_constant)
        self._tick_dt = self._physics.dt if self._physics else 1.0 / float(tick_rate)
        self.firmware = Firmware(
            servos,
            now=time.monotonic(),
            protocol_version=protocol_version,
            joint_count=joint_count,
            telemetry_rate=telemetry_rate,
            battery_voltage=battery_voltage,
            position_feedback=position_feedback,
            defects=defects,
        )
        """The state machine (read it under :attr:`lock`, or through the properties)."""
        self._stall_once = float(stall_once)
        rng = np.random.default_rng(seed)
        self._rx_faults, self._tx_faults = _ByteFaults(rng), _ByteFaults(rng)
        self.set_link_faults(drop=drop, corrupt=corrupt)
        self.lock = threading.RLock()
        self._thread: threading.Thread | None = None
        self._stop_requested = self._disappear_requested = False
        self._stall_until = 0.0
        self._master: int | None = None
        self._slave: int | None = None
        self._wake_r, self._wake_w = -1, -1
        self._rx_wire, self._tx_wire = _Wire(baud), _Wire(baud)
        self._counts = {"frames_sent": 0, "tx_overflow_bytes": 0, "backlog_discarded_bytes": 0}
        self.device = ""
        """Path of the pty's slave end: open it as the serial port."""

    # -- what a test may look at -------------------------------------------------------------

    state = property(lambda self: self.firmware.state, doc="The firmware state.")
    torque_on = property(lambda self: self.firmware.torque, doc="The servos are driven.")
    handshake_ok = property(lambda self: self.firmware.handshake_ok)
    limits_set = property(lambda self: self.firmware.limits_set, doc="SET_LIMITS accepted.")
    applied_targets = property(lambda self: self.firmware.applied_targets)
    state_log = property(lambda self: self.firmware.state_log, doc="(monotonic time, state).")

    @property
    def q_servo(self) -> np.ndarray:
        """(12,) measured servo angles [rad]."""
        return self.firmware.servos.q.copy()

    @property
    def q_urdf(self) -> np.ndarray:
        """(4, 3) measured joint angles in URDF terms [rad]."""
        return self.calibration.servo_to_urdf(self.q_servo.reshape(4, 3))

    @property
    def setpoint_servo(self) -> np.ndarray:
        """(12,) the servo setpoints [rad] (after limits and slew)."""
        return self.firmware.setpoint.copy()

    @property
    def limits(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(lower, upper [rad], max_speed [rad/s]) as configured, servo side, (12,) each."""
        fw = self.firmware
        return fw.lower.copy(), fw.upper.copy(), fw.max_speed.copy()

    @property
    def config(self) -> dict[str, float]:
        """The watchdog and telemetry settings in force."""
        fw = self.firmware
        return {
            "hold_timeout_ms": round(fw.hold_timeout * 1000),
            "limp_timeout_ms": round(fw.limp_timeout * 1000),
            "telemetry_rate_hz": 1.0 / fw.telemetry_period,
            "park_speed": fw.park_speed,
            "park_timeout": fw.park_timeout,
        }

    @property
    def stats(self) -> dict[str, float]:
        """Emulator counters (frames, injected faults, decoder and firmware statistics)."""
        fw = self.firmware
        d = fw.decoder.stats
        return {
            **self._counts,
            **fw.counts,
            "rx_frames_ok": d.frames_ok,
            "rx_crc_errors": d.crc_errors,
            "rx_framing_errors": d.framing_errors,
            "rx_malformed": d.malformed,
            "rx_dropped": d.dropped,
            "rx_errors": fw.rx_errors,
            "targets_applied": len(fw.applied_targets),
            "bytes_dropped_in": self._rx_faults.dropped,
            "bytes_corrupted_in": self._rx_faults.corrupted,
            "bytes_dropped_out": self._tx_faults.dropped,
            "bytes_corrupted_out": self._tx_faults.corrupted,
        }

    # -- lifecycle and fault injection -------------------------------------------------------

    def start(self) -> FirmwareEmulator:
        """Create the pty (both ends raw) and run the firmware loop in a thread."""
        if self._thread is not None:
            raise EmulatorError("the emulator is already running")
        master, slave = os.openpty()
        tty.setraw(master)
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self.device = os.ttyname(slave)
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_w, False)
        self._stop_requested = self._disappear_requested = False
        self._thread = threading.Thread(target=self._run, name="gaitlab-emulator", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the loop and close the pty (the host sees the device vanish). Idempotent."""
        self._stop_requested = True
        self._join()
        if self._physics is not None:
            self._physics.close()
            self._physics = None

    def disappear(self) -> None:
        """Close the emulator's end of the pty, like unplugging the USB cable."""
        self._disappear_requested = True
        self._join()

    def reboot(self) -> None:
        """Restart the firmware (as after a brownout): BOOT -> IDLE, no handshake, defaults."""
        with self.lock:
            self.firmware.boot(time.monotonic())

    def stall(self, seconds: float) -> None:
        """Hang the firmware loop for ``seconds``: it reads, writes and computes nothing
        meanwhile (the host can still write into the pty: an unresponsive device)."""
        self._stall_until = time.monotonic() + float(seconds)
        self._wake()

    def resume(self) -> None:
        """End a :meth:`stall` now."""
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
        both = (self._rx_faults, self._tx_faults)
        for value, targets, attr in (
            (drop, both, "drop"),
            (corrupt, both, "corrupt"),
            (drop_in, (self._rx_faults,), "drop"),
            (drop_out, (self._tx_faults,), "drop"),
            (corrupt_in, (self._rx_faults,), "corrupt"),
            (corrupt_out, (self._tx_faults,), "corrupt"),
        ):
            if value is not None:
                for faults in targets:
                    setattr(faults, attr, _fraction(attr, value))

    def inject_fault(self, fault: c.Fault, active: bool = True) -> None:
        """Raise or clear a fault condition (OVER_TEMPERATURE and SERVO_ERROR enter FAULT)."""
        with self.lock:
            self.firmware.inject_fault(fault, time.monotonic(), active)

    def wait_for(self, predicate: Callable[[FirmwareEmulator], bool], timeout: float) -> bool:
        """Poll ``predicate(self)`` every millisecond until true or ``timeout`` [s] passes."""
        deadline = time.monotonic() + timeout
        while not predicate(self):
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            time.sleep(min(1e-3, remaining))
        return True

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

    # -- the loop ----------------------------------------------------------------------------

    def _run(self) -> None:
        raise_thread_priority(LOOP_RT_PRIORITY, LOOP_NICENESS)
        master = self._master
        assert master is not None
        clock, fw = time.monotonic, self.firmware
        next_tick = clock() + self._tick_dt
        stall_pending = self._stall_once > 0
        while not (self._stop_requested or self._disappear_requested):
            now = clock()
            started = fw.streaming_since
            if stall_pending and started is not None and now >= started + STALL_DELAY:
                stall_pending = False
                self.stall(self._stall_once)
            if now < self._stall_until:
                self._sleep_while_stalled()
                continue
            with self.lock:
                if fw.check_watchdog(now):  # stalled: drop the backlog before reading on
                    self._discard_backlog(master)
            deadline = next_tick  # at least every tick: never a busy loop (see the priority)
            for t in (self._rx_wire.next_time(), self._tx_wire.next_time()):
                if t is not None:
                    deadline = min(deadline, t)
            try:
                ready, _, _ = select.select(
                    [master, self._wake_r], [], [], max(0.0, deadline - now)
                )
            except (OSError, ValueError):
                break
            if self._wake_r in ready:
                with contextlib.suppress(OSError):
                    os.read(self._wake_r, 4096)
            now = clock()
            if master in ready:
                self._rx_wire.push(self._rx_faults.apply(self._read(master)), now)
            incoming = self._rx_wire.pop_ready(now)
            with self.lock:
                out = fw.feed(incoming, now) if incoming else []
                if now >= next_tick:
                    out += fw.tick(now)
                    next_tick = max(next_tick + self._tick_dt, now - 5 * self._tick_dt)
                for msg in out:
                    self._send(msg, now, fw.next_seq())
            self._flush(clock())
        self._close_fds()

    def _read(self, master: int) -> bytes:
        try:
            return os.read(master, 4096)
        except BlockingIOError:
            return b""
        except OSError:  # EIO while no one has the slave open: nothing to read
            time.sleep(self._tick_dt)
            return b""

    def _discard_backlog(self, master: int) -> None:
        """Every byte already waiting (pty and emulated wire) is dropped, uncounted."""
        dropped = len(self._rx_wire.pop_ready(math.inf))
        self._rx_wire.clear()
        while chunk := self._read(master):
            dropped += len(chunk)
        self._counts["backlog_discarded_bytes"] += dropped

    def _sleep_while_stalled(self) -> None:
        while not (self._stop_requested or self._disappear_requested):
            remaining = self._stall_until - time.monotonic()  # re-read: resume() ends it early
            if remaining <= 0:
                return
            with contextlib.suppress(OSError, ValueError):
                ready, _, _ = select.select([self._wake_r], [], [], remaining)
                if ready:
                    os.read(self._wake_r, 4096)

    def _send(self, msg: m.Message, now: float, seq: int) -> None:
        self._counts["frames_sent"] += 1
        self._tx_wire.push(self._tx_faults.apply(encode_frame(msg, seq)), now)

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
