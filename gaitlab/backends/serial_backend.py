"""The serial hardware backend: joint targets to a microcontroller, telemetry back.

The wire protocol is ``serial_protocol.md`` (implemented in :mod:`gaitlab.backends.protocol`).
The microcontroller is authoritative for safety (its own watchdog, limits, e-stop latch); this
backend adds the host's half:

* :meth:`SerialBackend.step` never touches the port. It validates the target (NaN/inf never
  reach the wire), clamps it to the calibrated joint limits and rate-limits it to the calibrated
  speed (both are counted and reported in :attr:`~SerialBackend.status`, never silent), converts
  it to servo angles and leaves it in a one-slot mailbox: only the newest target is ever sent,
  nothing is queued. It returns the newest measured state.
* One background I/O thread owns the port: it sends each new target once (so if the control loop
  stalls, the firmware's watchdog sees silence and holds), sends heartbeats and commands
  (retransmitted until acknowledged), reads telemetry continuously and keeps link statistics.
  A thread, not a process: the control loop producing the targets runs in this interpreter
  anyway, so a separate I/O process would not shield it from the GIL; instead the backend lowers
  :func:`sys.setswitchinterval` to 0.2 ms while open, which brought 300 Hz send jitter next to
  a CPU-busy thread from ~5 ms to ~0.2 ms on this machine (``switch_interval=None`` leaves it).
* Telemetry watchdog: no telemetry for ``link_timeout`` (100 ms by default) and the link is
  declared lost: streaming stops, the backend disarms itself, :attr:`status` says why. A port
  error (unplugged adapter) does the same and never raises into the caller;
  :meth:`~SerialBackend.reconnect` opens the port again. Whatever happened, the robot is
  disarmed afterwards until :meth:`~SerialBackend.arm` is called again: never re-armed by itself.
* :meth:`~SerialBackend.arm` starts from the measured pose: the rate limiter is seeded from the
  telemetry, so the first targets move away from where the joints are, at most at the speed
  limit (the firmware seeds its own setpoint the same way).
"""

from __future__ import annotations

import atexit
import contextlib
import math
import os
import queue
import select
import sys
import threading
import time
import weakref
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import serial
from serial.tools import list_ports as _list_ports

from gaitlab.backends import protocol as p
from gaitlab.backends.base import Backend, BackendError, BackendStatus, RobotState
from gaitlab.backends.calibration import Calibration, default_calibration
from gaitlab.backends.protocol import ErrorCode, State
from gaitlab.robot.model import RobotModel

__all__ = [
    "DEFAULT_BAUD",
    "DEFAULT_LINK_TIMEOUT",
    "SerialBackend",
    "auto_telemetry_rate",
    "list_ports",
]

DEFAULT_BAUD = 1_000_000
"""Default baud rate: 300 Hz targets use 10 % of it, 300 Hz telemetry 21 %."""

DEFAULT_LINK_TIMEOUT = 0.1
"""No telemetry for this long [s] and the link is lost."""

DEFAULT_HEARTBEAT_RATE = 50.0
"""Heartbeats per second [Hz]: round-trip samples, and liveness while disarmed."""

ACK_RETRY_INTERVAL = 0.05
"""A command not acknowledged within this time [s] is sent again (with a new sequence number)."""

ACK_RETRIES = 6
"""A command is sent at most this many times (the e-stop: until confirmed)."""

CALIBRATION_RETRIES = 20
"""SET_LIMITS (80 bytes on the wire) is sent up to this many times by :meth:`set_calibration`."""

HELLO_RETRY_INTERVAL = 0.2
"""HELLO is repeated this often [s] during the handshake."""

RTT_WINDOW = 2000
"""Round-trip samples kept for the percentiles."""

TELEMETRY_FRAME = p.Telemetry.payload_size() + p.FRAME_OVERHEAD
"""Wire bytes of one TELEMETRY frame."""

TARGETS_FRAME = p.Targets.payload_size() + p.FRAME_OVERHEAD
"""Wire bytes of one TARGETS frame."""

MAX_WIRE_SHARE = 0.6
"""The automatic telemetry rate uses at most this share of the firmware-to-host direction."""

STATS_MAX_AGE = 0.1
""":attr:`SerialBackend.status` carries statistics at most this old [s]."""

_POLL_INTERVAL = 1e-3
"""Read polling period [s] for ports without a file descriptor (URL handlers, Windows)."""

_BITS_PER_BYTE = 10


def auto_telemetry_rate(baud: float, control_rate: float = 300.0) -> int:
    """The telemetry rate [Hz] a baud rate can carry: the control rate, or less so that telemetry
    stays within :data:`MAX_WIRE_SHARE` of the firmware-to-host direction (a multiple of 10 Hz,
    at least 10 Hz). 1 Mbaud -> 300 Hz, 115200 baud -> 100 Hz."""
    capacity = baud / _BITS_PER_BYTE  # bytes/s
    fits = MAX_WIRE_SHARE * capacity / TELEMETRY_FRAME
    return int(max(10, min(round(control_rate), 10 * math.floor(fits / 10))))


def list_ports() -> list[tuple[str, str]]:
    """Serial ports pyserial can see: (device, description), sorted by device."""
    return sorted((port.device, port.description) for port in _list_ports.comports())


@dataclass
class _Command:
    """A host message waiting for its ACK."""

    message: p.Message
    max_tries: int = ACK_RETRIES
    on_ack: Callable[[ErrorCode | int], None] | None = None
    cancels: tuple[int, ...] = ()
    """Types of pending commands this one makes obsolete (CLEAR cancels ESTOP retries)."""
    done: threading.Event = field(default_factory=threading.Event)
    code: ErrorCode | int | None = None
    error: str | None = None
    tries: int = 0
    sent_at: float = 0.0
    cancelled: bool = False

    def finish(self, code: ErrorCode | int | None, error: str | None = None) -> None:
        self.code, self.error = code, error
        if self.on_ack is not None and code is not None:
            self.on_ack(code)
        self.done.set()


class _Waker:
    """Lets the control thread wake the I/O thread that waits for bytes on the port."""

    def __init__(self, port: serial.SerialBase) -> None:
        try:
            fd = port.fileno()
        except (AttributeError, NotImplementedError, OSError, ValueError):
            fd = None
        self.fd: int | None = fd if isinstance(fd, int) and fd >= 0 else None
        self._event = threading.Event()
        self._r = self._w = -1
        if self.fd is not None:
            self._r, self._w = os.pipe()
            os.set_blocking(self._r, False)
            os.set_blocking(self._w, False)

    def notify(self) -> None:
        if self._w >= 0:
            with contextlib.suppress(OSError):
                os.write(self._w, b"\x01")
        else:
            self._event.set()

    def wait(self, timeout: float) -> None:
        """Until bytes arrive on the port, :meth:`notify` is called, or ``timeout`` [s]."""
        timeout = max(0.0, timeout)
        if self.fd is None:
            self._event.wait(min(timeout, _POLL_INTERVAL))
            self._event.clear()
            return
        ready, _, _ = select.select([self.fd, self._r], [], [], timeout)
        if self._r in ready:
            with contextlib.suppress(OSError):
                os.read(self._r, 4096)

    def close(self) -> None:
        for fd in (self._r, self._w):
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._r = self._w = -1


class SerialBackend(Backend):
    """A real robot behind a serial port (USB-UART, USB-CDC, or a pty from the emulator).

    Args:
        model: the robot.
        device: port name (``/dev/ttyUSB0``, ``COM3``, a pty path) or a pyserial URL.
        baud: baud rate (ignored by USB-CDC and ptys).
        calibration: URDF <-> servo mapping, limits and speed limits (default: from the model).
        dt: control period [s].
        link_timeout: no telemetry for this long [s] -> link lost (raised to at least 4
            telemetry periods).
        handshake_timeout: time [s] to wait for the firmware's answer and first telemetry.
        ack_timeout: time [s] :meth:`arm` waits for the firmware's acknowledgement.
        write_timeout: pyserial write timeout [s]; small and positive (0 would spin on a full
            output buffer, None would block forever).
        hold_timeout: firmware watchdog: ARMED -> HOLD after this long without targets [s].
        limp_timeout: firmware watchdog: HOLD -> LIMP after this further time [s].
        telemetry_rate: telemetry rate [Hz]; by default what ``baud`` can carry
            (:func:`auto_telemetry_rate`).
        park_speed: joint speed [rad/s] at which the firmware parks at the rest pose when
            disarmed or limp; 0 removes torque at once.
        park_timeout: parking gives up and removes torque after this long [s].
        heartbeat_rate: heartbeats per second [Hz].
        switch_interval: :func:`sys.setswitchinterval` [s] while the backend is open, if lower
            than the current one; None leaves the interpreter alone.
        keep_sent_targets: remember the last N targets sent, as (seq, raw wire values), in
            :attr:`sent_targets` (for tests and link debugging).

    Raises:
        BackendError: the port cannot be opened, no firmware answers, or it speaks another
            protocol version or drives another number of joints, or refuses the configuration.
    """

    name = "serial"
    has_physics = True
    teleports = False
    needs_arming = True

    def __init__(
        self,
        model: RobotModel,
        device: str,
        *,
        baud: int = DEFAULT_BAUD,
        calibration: Calibration | None = None,
        dt: float = 1.0 / 300.0,
        link_timeout: float = DEFAULT_LINK_TIMEOUT,
        handshake_timeout: float = 2.0,
        ack_timeout: float = 0.3,
        write_timeout: float = 0.02,
        hold_timeout: float = 0.1,
        limp_timeout: float = 1.0,
        telemetry_rate: float | None = None,
        park_speed: float = 0.5,
        park_timeout: float = 3.0,
        heartbeat_rate: float = DEFAULT_HEARTBEAT_RATE,
        switch_interval: float | None = 2e-4,
        keep_sent_targets: int = 0,
    ) -> None:
        super().__init__(model, dt=dt)
        for key, value in (
            ("baud", baud),
            ("link_timeout", link_timeout),
            ("handshake_timeout", handshake_timeout),
            ("ack_timeout", ack_timeout),
            ("write_timeout", write_timeout),
            ("hold_timeout", hold_timeout),
            ("park_timeout", park_timeout),
            ("heartbeat_rate", heartbeat_rate),
        ):
            if not (math.isfinite(value) and value > 0):
                raise BackendError(f"{key}: must be positive, got {value}")
        if not (math.isfinite(limp_timeout) and limp_timeout >= 0):
            raise BackendError(f"limp_timeout: must be >= 0 s, got {limp_timeout}")
        if not (math.isfinite(park_speed) and park_speed >= 0):
            raise BackendError(f"park_speed: must be >= 0 rad/s, got {park_speed}")
        if not 0.01 <= hold_timeout <= 1.0 or limp_timeout > 10.0 or park_timeout > 60.0:
            raise BackendError(
                "watchdog timing out of the protocol's range: hold_timeout 0.01..1 s, "
                "limp_timeout 0..10 s, park_timeout 0.1..60 s"
            )
        self.device = str(device)
        self.baud = int(baud)
        self.calibration = calibration or default_calibration(model)
        if self.calibration.joint_names != model.joint_names:
            raise BackendError(f"the calibration is for other joints than robot {model.name}'s")
        rate = auto_telemetry_rate(baud, 1.0 / dt) if telemetry_rate is None else telemetry_rate
        if not (math.isfinite(rate) and 1 <= rate <= 1000):
            raise BackendError(f"telemetry_rate: must be in [1, 1000] Hz, got {rate}")
        self.telemetry_rate = float(rate)
        self.link_timeout = max(float(link_timeout), 4.0 / self.telemetry_rate)
        self.handshake_timeout = float(handshake_timeout)
        self.ack_timeout = float(ack_timeout)
        self.write_timeout = float(write_timeout)
        self._configure_msg = p.Configure(
            hold_timeout_ms=round(hold_timeout * 1000),
            limp_timeout_ms=round(limp_timeout * 1000),
            telemetry_rate_hz=round(self.telemetry_rate),
            park_speed_mrad_s=min(0xFFFF, round(park_speed * 1000)),
            park_timeout_ms=max(100, round(park_timeout * 1000)),
        )
        self._heartbeat_period = 1.0 / heartbeat_rate
        self._switch_interval = switch_interval
        self._saved_switch_interval: float | None = None

        self._clock = time.monotonic
        self._t0 = self._clock()
        self._closed = False
        self._port: serial.SerialBase | None = None
        self._waker: _Waker | None = None
        self._thread: threading.Thread | None = None
        self._stop_io = threading.Event()
        self._commands: queue.SimpleQueue[_Command] = queue.SimpleQueue()
        self._slot_lock = threading.Lock()
        self._slot: tuple[int, ...] | None = None
        self.sent_targets: deque[tuple[int, tuple[int, ...]]] = deque(
            maxlen=max(0, int(keep_sent_targets))
        )
        """(seq, raw int16 servo targets) of the last targets sent (``keep_sent_targets``)."""

        # Shared with the I/O thread: replaced as whole references.
        self._telemetry: p.Telemetry | None = None
        self._telemetry_at = 0.0
        self._firmware: p.HelloReply | None = None
        self._link_ok = False
        self._link_message = "not connected"
        self._armed = False
        self._estop_latched = False
        self._base_height = 0.0

        # Control-thread state.
        self._q_cmd = np.array(self.calibration.rest, dtype=float)
        self._last_step_time: float | None = None
        self._clamped = 0
        self._rate_limited = 0
        self._last_clamp: str | None = None

        self._counts: dict[str, float] = {}
        self._decoder = p.FrameDecoder()
        self._io = _IoState(self._clock())
        self._fault_counts: dict[str, int] = {}
        self._rtt_ms: deque[float] = deque(maxlen=RTT_WINDOW)
        self._stats_cache: tuple[float, dict[str, float]] | None = None
        self._measured: tuple[p.Telemetry | None, bool, _Measured] | None = None
        self._connect()
        # An e-stop at interpreter exit too (the I/O thread is a daemon and would just vanish);
        # a weak reference, so the hook does not keep a dropped backend alive.
        ref = weakref.ref(self)

        def close_at_exit() -> None:
            backend = ref()
            if backend is not None:
                backend.close()

        self._atexit_hook = close_at_exit
        atexit.register(close_at_exit)

    # -- public API --------------------------------------------------------------------------

    @property
    def firmware(self) -> p.HelloReply | None:
        """The firmware's HELLO_REPLY (version, joint count, capabilities)."""
        return self._firmware

    @property
    def rtt_samples_ms(self) -> list[float]:
        """The recent heartbeat round-trip times [ms], oldest first (up to 2000)."""
        return list(self._rtt_ms)

    @property
    def last_clamp(self) -> str | None:
        """Why the last clamped target was clamped (joint, value, limit), or None."""
        return self._last_clamp

    def reset(self, q: np.ndarray, *, base_height: float) -> RobotState:
        """Move nothing; remember ``base_height`` (reported as the body height, which the
        hardware does not measure) and return the measured state."""
        self._check_target(q)
        height = float(base_height)
        if not math.isfinite(height):
            raise BackendError(f"base_height: must be a finite length in m, got {base_height}")
        self._base_height = height
        return self._state(self._clock())

    def step(self, q_target: np.ndarray) -> RobotState:
        """Hand ``q_target`` (4, 3) [rad] to the I/O thread (while armed) and return the newest
        measured state. Never blocks on I/O and never raises for link trouble.

        Raises:
            BackendError: wrongly shaped targets or NaN/inf values (nothing is sent).
        """
        q = self._check_target(q_target)
        if self._closed:
            raise BackendError("the serial backend is closed")
        now = self._clock()
        cal = self.calibration
        clamped, mask = cal.clamp(q)
        if mask.any():
            self._note_clamp(q, mask)
        if self._armed and self._link_ok:
            last = self._last_step_time
            elapsed = self.dt if last is None else min(max(now - last, 0.0), self.dt)
            limit = cal.max_speed * elapsed
            delta = clamped - self._q_cmd
            limited = np.clip(delta, -limit, limit)
            if np.any(limited != delta):
                self._rate_limited += 1
            self._q_cmd = self._q_cmd + limited
            try:
                raw = p.encode_angles(cal.urdf_to_servo(self._q_cmd))
            except p.ProtocolError as exc:  # only a calibration beyond the wire range
                raise BackendError(f"joint targets: {exc}") from None
            with self._slot_lock:
                if self._slot is not None:
                    self._count("targets_overwritten")
                self._slot = raw
            if self._waker is not None:
                self._waker.notify()
        else:
            self._q_cmd = cal.clamp(self._measured_q())[0]
        self._last_step_time = now
        return self._state(now)

    def arm(self) -> None:
        """Start executing targets, from the measured pose. Waits for the firmware's ACK.

        Raises:
            BackendError: link down, e-stop latched, firmware fault, or the firmware refused or
                did not answer (it is then told to disarm).
        """
        self._check_open()
        if not self._link_ok:
            raise BackendError(f"cannot arm: {self._link_message}")
        if self._estop_latched:
            raise BackendError("cannot arm: the e-stop is latched; clear it first")
        tel = self._telemetry
        if tel is not None and tel.state == State.FAULT:
            faults = ", ".join(p.fault_names(tel.faults)) or "unknown"
            raise BackendError(f"cannot arm: the firmware reports a fault ({faults})")
        if self._armed:
            return
        cmd = self._submit(p.Arm())
        if not cmd.done.wait(self.ack_timeout + ACK_RETRY_INTERVAL):
            cmd.cancelled = True
        if cmd.code != ErrorCode.OK:
            self._submit(p.Disarm())
            reason = cmd.error or (
                f"no answer within {self.ack_timeout:g} s"
                if cmd.code is None
                else _code_name(cmd.code)
            )
            raise BackendError(f"the firmware did not arm: {reason}")
        self._q_cmd = self.calibration.clamp(self._measured_q())[0]
        self._last_step_time = None
        self._armed = True
        self._link_message = "armed"

    def disarm(self) -> None:
        """Stop streaming; the firmware parks slowly at the rest pose, then removes torque."""
        self._armed = False
        self._clear_slot()
        if self._port is not None and not self._closed:
            self._submit(p.Disarm())
            self._link_message = "disarmed" if self._link_ok else self._link_message

    def estop(self) -> None:
        """Emergency stop: torque off now, latched until :meth:`clear_estop`. Never raises; the
        ESTOP frame is repeated until the firmware confirms it."""
        self._armed = False
        self._estop_latched = True
        self._clear_slot()
        if self._port is not None and not self._closed:
            self._submit(p.Estop(), max_tries=1_000_000)

    def clear_estop(self) -> None:
        """Clear the latched e-stop (and a firmware FAULT whose cause is gone). The robot stays
        disarmed. :attr:`status` shows ``estopped`` False once the firmware confirms.

        Raises:
            BackendError: the link is down.
        """
        self._check_open()
        if not self._link_ok:
            raise BackendError(f"cannot clear the e-stop: {self._link_message}")

        def on_ack(code: ErrorCode | int) -> None:
            if code == ErrorCode.OK:
                self._estop_latched = False
                self._link_message = "e-stop cleared; disarmed"
            else:
                self._link_message = f"e-stop not cleared: {_code_name(code)}"

        self._submit(p.ClearEstop(), on_ack=on_ack, cancel=(p.Estop.TYPE,))

    def reconnect(self, device: str | None = None) -> None:
        """Close the port, open it (or ``device``) again and redo the handshake. The robot is
        disarmed afterwards; an e-stop latched here stays latched (it is sent again to the
        firmware, which may never have received it) until :meth:`clear_estop`.

        Raises:
            BackendError: as the constructor.
        """
        self._check_open()
        self._shutdown_io()
        self._armed = False
        estop_wanted = self._estop_latched
        self._estop_latched = False
        if device is not None:
            self.device = str(device)
        self._connect()
        if estop_wanted:
            self.estop()
            self._link_message = "e-stop latched"

    def set_calibration(self, calibration: Calibration) -> None:
        """Use another calibration (e.g. after adjusting an offset); sends the new limits and
        rest pose. Only while disarmed; on any error the old calibration stays in force.

        Raises:
            BackendError: armed, link down, wrong joints, or the firmware refused the limits.
        """
        self._check_open()
        if self._armed:
            raise BackendError("disarm before changing the calibration")
        if not self._link_ok:
            raise BackendError(f"cannot change the calibration: {self._link_message}")
        if calibration.joint_names != self.model.joint_names:
            raise BackendError(
                f"the calibration is for other joints than robot {self.model.name}'s"
            )
        tries = CALIBRATION_RETRIES
        for msg in _calibration_messages(calibration):
            cmd = self._submit(msg, max_tries=tries)
            cmd.done.wait(ACK_RETRY_INTERVAL * (tries + 1))
            if cmd.code != ErrorCode.OK:
                self._submit(p.SetLimits.from_radians(*_servo_limits(self.calibration)))
                self._submit(_rest_message(self.calibration))
                reason = cmd.error or ("no answer" if cmd.code is None else _code_name(cmd.code))
                raise BackendError(f"the firmware refused the calibration ({msg.NAME}: {reason})")
        self.calibration = calibration

    @property
    def status(self) -> BackendStatus:
        """Armed / e-stop / link state, a message, and link statistics."""
        tel = self._telemetry
        parts = [self._link_message]
        if tel is not None:
            parts.append(f"firmware {State(tel.state).name}")
            faults = p.fault_names(tel.faults)
            if faults:
                parts.append("faults: " + ", ".join(faults))
        if self._last_clamp is not None:
            parts.append(f"clamped {self._clamped} targets, last: {self._last_clamp}")
        return BackendStatus(
            armed=self._armed and self._link_ok,
            estopped=self._estop_latched or (tel is not None and tel.state == State.ESTOP),
            link_ok=self._link_ok,
            message="; ".join(parts),
            stats=self._cached_stats(),
        )

    def _cached_stats(self) -> dict[str, float]:
        """:attr:`stats`, recomputed at most every :data:`STATS_MAX_AGE` (the runner reads the
        status every tick; the percentiles are not free)."""
        now = self._clock()
        cached = self._stats_cache
        if cached is None or now - cached[0] > STATS_MAX_AGE:
            cached = (now, self.stats)
            self._stats_cache = cached
        return cached[1]

    @property
    def stats(self) -> dict[str, float]:
        """Link statistics (see serial_protocol.md, section 8, for the keys)."""
        out = dict(self._counts)
        io, d = self._io, self._decoder.stats
        out.update(
            tx_bytes=float(io.tx_bytes),
            rx_bytes=float(io.rx_bytes),
            frames_tx=float(io.frames_tx),
            frames_rx=float(d.frames_ok),
            targets_sent=float(io.targets),
            telemetry_received=float(io.telemetry),
            crc_errors=float(d.crc_errors),
            framing_errors=float(d.framing_errors),
            malformed=float(d.malformed),
            rx_dropped=float(d.dropped),
            rx_late=float(d.late),
        )
        rtt = np.array(list(self._rtt_ms))
        if rtt.size:
            out["rtt_ms_p50"] = float(np.percentile(rtt, 50))
            out["rtt_ms_p99"] = float(np.percentile(rtt, 99))
            out["rtt_ms_last"] = float(rtt[-1])
        out["rtt_samples"] = float(rtt.size)
        if self._telemetry is not None:
            out["telemetry_age_ms"] = 1000.0 * (self._clock() - self._telemetry_at)
            out["mcu_rx_errors"] = float(self._telemetry.rx_errors)
        out["clamped_targets"] = float(self._clamped)
        out["rate_limited_targets"] = float(self._rate_limited)
        for name, n in self._fault_counts.items():
            out[f"fault_{name}"] = float(n)
        capacity = self.baud / _BITS_PER_BYTE
        out["wire_load_tx_pct"] = 100.0 * out.get("tx_bytes_per_s", 0.0) / capacity
        out["wire_load_rx_pct"] = 100.0 * out.get("rx_bytes_per_s", 0.0) / capacity
        return out

    def close(self) -> None:
        """Send an e-stop (if the link allows), stop the I/O thread, close the port. Idempotent."""
        if self._closed:
            return
        if self._thread is not None and self._thread.is_alive():
            cmd = self._submit(p.Estop(), max_tries=3)
            cmd.done.wait(0.15)
        elif self._port is not None:
            with contextlib.suppress(serial.SerialException, OSError, ValueError):
                self._port.write(p.encode_frame(p.Estop(), self._tx_seq))
        self._closed = True
        self._armed = False
        self._shutdown_io()
        self._link_ok = False
        self._link_message = "closed"
        hook = getattr(self, "_atexit_hook", None)
        if hook is not None:
            atexit.unregister(hook)

    def __del__(self) -> None:
        with contextlib.suppress(Exception):
            if not self._closed:
                self.close()

    # -- control-thread helpers --------------------------------------------------------------

    def _check_open(self) -> None:
        if self._closed:
            raise BackendError("the serial backend is closed")

    def _clear_slot(self) -> None:
        with self._slot_lock:
            self._slot = None

    def _note_clamp(self, q: np.ndarray, mask: np.ndarray) -> None:
        self._clamped += 1
        i, j = (int(k) for k in np.argwhere(mask)[0])
        value = float(q[i, j])
        lo, hi = float(self.calibration.lower[i, j]), float(self.calibration.upper[i, j])
        side = f"> upper limit {hi:+.3f}" if value > hi else f"< lower limit {lo:+.3f}"
        self._last_clamp = f"{self.model.joint_names[i][j]} {value:+.3f} rad {side} rad"

    def _measured_q(self) -> np.ndarray:
        """(4, 3) measured URDF angles; the last command where the firmware cannot measure."""
        return self._measurement().q.copy()

    def _measurement(self) -> _Measured:
        """The newest telemetry in gaitlab terms, converted once per telemetry frame."""
        tel, link_ok = self._telemetry, self._link_ok
        cached = self._measured
        if cached is not None and cached[0] is tel and cached[1] == link_ok and tel is not None:
            return cached[2]
        faults: tuple[str, ...] = ()
        battery = None
        orientation = np.array([1.0, 0.0, 0.0, 0.0])
        angular_velocity = np.zeros(3)
        if tel is None:
            q = self._q_cmd.copy()
        else:
            q = self.calibration.servo_to_urdf(tel.q_rad.reshape(4, 3))
            faults = p.fault_names(tel.faults)
            if not np.all(np.isfinite(q)):
                faults += ("q_unavailable",)
                q = np.where(np.isfinite(q), q, self._q_cmd)
            battery = tel.battery_voltage
            if tel.imu_valid:
                orientation = tel.orientation_wxyz
                angular_velocity = _rotate(orientation, tel.gyro_rad_s)
        if not self._link_ok:
            faults += ("link_lost",)
        measured = _Measured(q, faults, battery, orientation, angular_velocity)
        self._measured = (tel, link_ok, measured)
        return measured

    def _state(self, now: float) -> RobotState:
        m = self._measurement()
        return RobotState(
            t=now - self._t0,
            q=m.q.copy(),
            base_position=np.array([0.0, 0.0, self._base_height]),
            base_orientation=m.orientation.copy(),
            base_angular_velocity=m.angular_velocity.copy(),
            battery_voltage=m.battery,
            faults=m.faults,
        )

    def _submit(
        self,
        message: p.Message,
        *,
        max_tries: int = ACK_RETRIES,
        on_ack: Callable[[ErrorCode | int], None] | None = None,
        cancel: tuple[int, ...] = (),
    ) -> _Command:
        cmd = _Command(message, max_tries=max_tries, on_ack=on_ack, cancels=cancel)
        if self._thread is None or not self._thread.is_alive():
            cmd.finish(None, self._link_message)
            return cmd
        self._commands.put(cmd)
        if self._waker is not None:
            self._waker.notify()
        return cmd

    def _count(self, key: str, n: float = 1.0) -> None:
        self._counts[key] = self._counts.get(key, 0.0) + n

    # -- connection --------------------------------------------------------------------------

    def _open_port(self) -> serial.SerialBase:
        try:
            return serial.serial_for_url(
                self.device,
                baudrate=self.baud,
                timeout=0,
                write_timeout=self.write_timeout,
            )
        except (serial.SerialException, OSError, ValueError) as exc:
            raise BackendError(f"cannot open serial port {self.device}: {exc}") from None

    def _connect(self) -> None:
        self._telemetry = None  # the pose is whatever the new session measures
        port = self._open_port()
        try:
            with contextlib.suppress(serial.SerialException, OSError, NotImplementedError):
                port.reset_input_buffer()
            decoder = p.FrameDecoder()
            self._tx_seq = 0
            self._handshake(port, decoder)
        except BaseException:
            with contextlib.suppress(Exception):
                port.close()
            raise
        if self._switch_interval is not None and self._saved_switch_interval is None:
            current = sys.getswitchinterval()
            if current > self._switch_interval:
                self._saved_switch_interval = current
                sys.setswitchinterval(self._switch_interval)
        self._port = port
        self._decoder = decoder
        self._io = _IoState(self._clock())
        self._waker = _Waker(port)
        self._link_ok = True
        self._link_message = "disarmed" if not self._estop_latched else "e-stop latched"
        self._stop_io.clear()
        self._thread = threading.Thread(
            target=self._io_main,
            args=(port, decoder, self._waker),
            name="gaitlab-serial-io",
            daemon=True,
        )
        self._thread.start()

    def _handshake(self, port: serial.SerialBase, decoder: p.FrameDecoder) -> None:
        """HELLO, check the answer, configure, wait for telemetry: before the I/O thread runs."""
        deadline = self._clock() + self.handshake_timeout
        reply: p.HelloReply | None = None
        next_hello = 0.0
        while reply is None:
            now = self._clock()
            if now >= deadline:
                raise BackendError(
                    f"no answer from a gaitlab firmware on {self.device} within "
                    f"{self.handshake_timeout:g} s (wrong port or baud rate?)"
                )
            if now >= next_hello:
                self._write_sync(port, p.Hello())
                next_hello = now + HELLO_RETRY_INTERVAL
            for frame in self._read_sync(port, decoder, min(deadline, next_hello)):
                if isinstance(frame.message, p.HelloReply):
                    reply = frame.message
                    break
        if reply.version != p.PROTOCOL_VERSION:
            raise BackendError(
                f"the firmware on {self.device} speaks protocol version {reply.version}, gaitlab "
                f"speaks version {p.PROTOCOL_VERSION}: update the firmware or gaitlab"
            )
        if reply.joint_count != p.NUM_JOINTS:
            raise BackendError(
                f"the firmware on {self.device} drives {reply.joint_count} joints, robot "
                f"{self.model.name} has {p.NUM_JOINTS}: wrong firmware for this robot"
            )
        self._firmware = reply
        if reply.state == State.ESTOP:
            self._estop_latched = True
        for msg in (self._configure_msg, *_calibration_messages(self.calibration)):
            code = self._request_sync(port, decoder, msg, deadline)
            if code != ErrorCode.OK:
                raise BackendError(
                    f"the firmware on {self.device} refused {msg.NAME}: {_code_name(code)}"
                )
        while self._telemetry is None:
            if self._clock() >= deadline:
                raise BackendError(f"the firmware on {self.device} answered but sends no telemetry")
            self._read_sync(port, decoder, min(deadline, self._clock() + 0.01))

    def _write_sync(self, port: serial.SerialBase, msg: p.Message) -> int:
        seq = self._tx_seq
        self._tx_seq = (seq + 1) & 0xFFFF
        try:
            port.write(p.encode_frame(msg, seq))
        except (serial.SerialException, OSError) as exc:
            raise BackendError(f"cannot write to {self.device}: {exc}") from None
        return seq

    def _read_sync(
        self, port: serial.SerialBase, decoder: p.FrameDecoder, until: float
    ) -> list[p.Frame]:
        """Frames read until ``until`` or the first frames; telemetry is recorded."""
        out: list[p.Frame] = []
        while not out:
            try:
                data = port.read(4096)
            except (serial.SerialException, OSError) as exc:
                raise BackendError(f"cannot read from {self.device}: {exc}") from None
            if data:
                out = decoder.feed_frames(data)
                for frame in out:
                    if isinstance(frame.message, p.Telemetry):
                        self._telemetry, self._telemetry_at = frame.message, self._clock()
                continue
            remaining = until - self._clock()
            if remaining <= 0:
                break
            time.sleep(min(remaining, 5e-4))
        return out

    def _request_sync(
        self, port: serial.SerialBase, decoder: p.FrameDecoder, msg: p.Message, deadline: float
    ) -> ErrorCode | int:
        while True:  # a lossy link may need many tries; the handshake deadline bounds them
            seq = self._write_sync(port, msg)
            until = min(deadline, self._clock() + ACK_RETRY_INTERVAL)
            while self._clock() < until:
                for frame in self._read_sync(port, decoder, until):
                    m = frame.message
                    if isinstance(m, p.Ack) and m.acked_seq == seq and m.acked_type == msg.TYPE:
                        return m.error
            if self._clock() >= deadline:
                break
        raise BackendError(f"the firmware on {self.device} did not acknowledge {msg.NAME}")

    def _shutdown_io(self) -> None:
        self._stop_io.set()
        if self._waker is not None:
            self._waker.notify()
        thread, self._thread = self._thread, None
        if thread is not None and thread is not threading.current_thread():
            thread.join(1.0)
        port, self._port = self._port, None
        if port is not None:
            with contextlib.suppress(Exception):
                port.close()
        if self._waker is not None:
            self._waker.close()
            self._waker = None
        while True:
            try:
                self._commands.get_nowait().finish(None, "link closed")
            except queue.Empty:
                break
        if self._saved_switch_interval is not None and self._closed:
            sys.setswitchinterval(self._saved_switch_interval)
            self._saved_switch_interval = None

    # -- the I/O thread ----------------------------------------------------------------------

    def _io_main(self, port: serial.SerialBase, decoder: p.FrameDecoder, waker: _Waker) -> None:
        io = self._io
        pending: dict[int, _Command] = {}
        try:
            self._io_loop(port, decoder, waker, io, pending)
        except (serial.SerialException, OSError) as exc:
            self._lose_link(f"link lost: port error ({exc})")
        except Exception as exc:  # never die silently: report and stop streaming
            self._lose_link(f"link lost: I/O thread failed ({type(exc).__name__}: {exc})")
        finally:
            for cmd in pending.values():
                cmd.finish(None, self._link_message)

    def _io_loop(
        self,
        port: serial.SerialBase,
        decoder: p.FrameDecoder,
        waker: _Waker,
        io: _IoState,
        pending: dict[int, _Command],
    ) -> None:
        clock = self._clock
        next_heartbeat = clock()
        while not self._stop_io.is_set():
            now = clock()
            wake_at = min(next_heartbeat, now + 0.01)
            if pending:
                wake_at = min(
                    wake_at, min(c.sent_at for c in pending.values()) + ACK_RETRY_INTERVAL
                )
            if self._link_ok:
                wake_at = min(wake_at, self._telemetry_at + self.link_timeout)
            waker.wait(wake_at - now)
            if self._stop_io.is_set():
                return
            data = port.read(4096)
            now = clock()
            if data:
                io.rx_bytes += len(data)
                for frame in decoder.feed_frames(data):
                    self._on_frame(frame, now, pending, io)
            # Commands before the target: an e-stop overtakes everything.
            while True:
                try:
                    cmd = self._commands.get_nowait()
                except queue.Empty:
                    break
                for other in pending.values():
                    if other.message.TYPE in cmd.cancels:
                        other.cancelled = True
                self._transmit(port, cmd, now, pending, io)
            with self._slot_lock:
                raw, self._slot = self._slot, None
            if raw is not None and self._armed and self._link_ok:
                seq = self._send(port, p.Targets(q=raw), io)
                io.targets += 1
                if self.sent_targets.maxlen:
                    self.sent_targets.append((seq, raw))
            if now >= next_heartbeat:
                stamp = int(clock() * 1e6) & 0xFFFFFFFF
                self._send(port, p.Heartbeat(host_time_us=stamp), io)
                next_heartbeat = max(next_heartbeat + self._heartbeat_period, now)
            for seq, cmd in list(pending.items()):
                if cmd.cancelled:
                    del pending[seq]
                    cmd.finish(None, "cancelled")
                elif now - cmd.sent_at > ACK_RETRY_INTERVAL:
                    del pending[seq]
                    if cmd.tries >= cmd.max_tries:
                        self._count("acks_missing")
                        cmd.finish(None, f"no ACK for {cmd.message.NAME} after {cmd.tries} tries")
                    else:
                        self._count("retransmits")
                        self._transmit(port, cmd, now, pending, io)
            if self._link_ok and now - self._telemetry_at > self.link_timeout:
                silent = 1000.0 * (now - self._telemetry_at)
                self._lose_link(f"link lost: no telemetry for {silent:.0f} ms", hard=False)
            self._update_rates(now, io)

    def _send(self, port: serial.SerialBase, msg: p.Message, io: _IoState) -> int:
        seq = self._tx_seq
        self._tx_seq = (seq + 1) & 0xFFFF
        frame = p.encode_frame(msg, seq)
        try:
            port.write(frame)
        except serial.SerialTimeoutException:
            self._count("write_timeouts")
            if self._link_ok:
                self._lose_link(
                    "link lost: write timed out (the firmware is not reading)", hard=False
                )
            return seq
        io.tx_bytes += len(frame)
        io.frames_tx += 1
        return seq

    def _transmit(
        self,
        port: serial.SerialBase,
        cmd: _Command,
        now: float,
        pending: dict[int, _Command],
        io: _IoState,
    ) -> None:
        seq = self._send(port, cmd.message, io)
        cmd.tries += 1
        cmd.sent_at = now
        pending[seq] = cmd

    def _on_frame(
        self, frame: p.Frame, now: float, pending: dict[int, _Command], io: _IoState
    ) -> None:
        msg = frame.message
        if isinstance(msg, p.Telemetry):
            self._on_telemetry(msg, now, pending)
            io.telemetry += 1
        elif isinstance(msg, p.HeartbeatReply):
            rtt_us = (int(now * 1e6) - msg.host_time_us) & 0xFFFFFFFF
            if rtt_us < 10_000_000:
                self._rtt_ms.append(rtt_us / 1000.0)
        elif isinstance(msg, p.Ack):
            cmd = pending.get(msg.acked_seq)
            if cmd is not None and msg.acked_type == cmd.message.TYPE:
                del pending[msg.acked_seq]
                if msg.code != ErrorCode.OK:
                    self._count("nacks")
                cmd.finish(msg.error)

    def _on_telemetry(self, tel: p.Telemetry, now: float, pending: dict[int, _Command]) -> None:
        self._telemetry, self._telemetry_at = tel, now
        for name in p.fault_names(tel.faults):
            self._fault_counts[name] = self._fault_counts.get(name, 0) + 1
        state = State(tel.state)
        if state == State.ESTOP:
            self._estop_latched = True
            self._armed = False
            for cmd in list(pending.values()):
                if isinstance(cmd.message, p.Estop):
                    cmd.cancelled = True  # confirmed by the telemetry
        if not self._link_ok:
            self._link_ok = True
            self._armed = False
            self._link_message = "link recovered; disarmed (arm again)"
            if state != State.ESTOP:
                self._commands.put(_Command(p.Disarm()))
        elif self._armed and state not in (State.ARMED, State.HOLD):
            self._armed = False
            self._clear_slot()
            why = "no targets for too long" if state == State.LIMP else "on its own"
            self._link_message = f"disarmed: the firmware went {state.name} ({why})"

    def _lose_link(self, message: str, *, hard: bool = True) -> None:
        if self._link_ok or hard:
            self._count("link_losses")
        self._link_ok = False
        self._armed = False
        self._clear_slot()
        self._link_message = message + ("; reconnect()" if hard else "")

    def _update_rates(self, now: float, io: _IoState) -> None:
        """Rates over windows of 1 s."""
        span = now - io.window_start
        if span < 1.0:
            return
        c = self._counts
        c["tx_bytes_per_s"] = (io.tx_bytes - io.window_tx) / span
        c["rx_bytes_per_s"] = (io.rx_bytes - io.window_rx) / span
        c["target_rate_hz"] = (io.targets - io.window_targets) / span
        c["telemetry_rate_hz"] = (io.telemetry - io.window_telemetry) / span
        io.window_start = now
        io.window_tx, io.window_rx = io.tx_bytes, io.rx_bytes
        io.window_targets, io.window_telemetry = io.targets, io.telemetry


@dataclass(frozen=True)
class _Measured:
    """One telemetry frame in gaitlab terms."""

    q: np.ndarray
    faults: tuple[str, ...]
    battery: float | None
    orientation: np.ndarray
    angular_velocity: np.ndarray


@dataclass
class _IoState:
    """Counters owned by the I/O thread."""

    window_start: float
    tx_bytes: int = 0
    rx_bytes: int = 0
    frames_tx: int = 0
    targets: int = 0
    telemetry: int = 0
    window_tx: int = 0
    window_rx: int = 0
    window_targets: int = 0
    window_telemetry: int = 0


def _code_name(code: ErrorCode | int) -> str:
    try:
        return ErrorCode(code).name
    except ValueError:
        return f"error code {int(code)}"


def _servo_limits(cal: Calibration) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    lo, hi = cal.servo_limits()
    return lo.ravel(), hi.ravel(), cal.servo_max_speed().ravel()


def _rest_message(cal: Calibration) -> p.SetRest:
    return p.SetRest.from_radians(cal.urdf_to_servo(cal.rest).ravel())


def _calibration_messages(cal: Calibration) -> tuple[p.Message, p.Message]:
    return p.SetLimits.from_radians(*_servo_limits(cal)), _rest_message(cal)


def _rotate(wxyz: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate a body-frame vector into the world frame by the unit quaternion w, x, y, z."""
    w, x, y, z = wxyz
    u = np.array([x, y, z])
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)
