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
  error (unplugged adapter) does the same and never raises into the caller.
* Connecting never blocks the control loop: each connection is a session whose own thread opens
  the port, does the handshake and then runs the I/O loop. :meth:`~SerialBackend.reconnect`
  returns at once; :attr:`status` says "connecting to ...", then either "connected" or why not
  (``link_ok`` is True only between a completed handshake and the next link loss). Only the
  constructor waits for its first session, so that a port that cannot be opened or firmware
  that does not answer is an error there. Whatever happened, the robot is disarmed afterwards
  until :meth:`~SerialBackend.arm` is called again: never re-armed by itself; an e-stop latched
  on the host is sent again after every handshake.
* :meth:`~SerialBackend.arm` starts from the measured pose: the rate limiter is seeded from the
  telemetry, so the first targets move away from where the joints are, at most at the speed
  limit (the firmware seeds its own setpoint the same way).
"""

from __future__ import annotations

import atexit
import contextlib
import math
import queue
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
from gaitlab.backends.serial_port import PortWaker, open_port, port_fd, write_all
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


SESSION_JOIN_TIMEOUT = 2.0
"""A new session waits at most this long [s] for the previous one's thread to let go of the
port (its waits wake at once on cancellation; writes are bounded by ``write_timeout``)."""


@dataclass(eq=False)
class _Session:
    """One connection: open the port, handshake, then the I/O loop, all in one thread that owns
    the port. A reconnection cancels it and starts another; a session that is no longer the
    backend's current one never changes the backend's state again."""

    device: str
    commands: queue.SimpleQueue[_Command] = field(default_factory=queue.SimpleQueue)
    """Commands for this session's I/O loop (those submitted while connecting wait here)."""
    stop: threading.Event = field(default_factory=threading.Event)
    settled: threading.Event = field(default_factory=threading.Event)
    """Set once the handshake succeeded or failed."""
    live: bool = False
    """The handshake succeeded and the I/O loop runs (False again when it ends)."""
    error: str | None = None
    """Why the connection failed."""
    waker: PortWaker | None = None
    thread: threading.Thread | None = None
    firmware: p.HelloReply | None = None
    telemetry: p.Telemetry | None = None
    telemetry_at: float = 0.0

    def cancel(self) -> None:
        self.stop.set()
        waker = self.waker
        if waker is not None:
            waker.notify()

    @property
    def alive(self) -> bool:
        return self.thread is not None and self.thread.is_alive()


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
        handshake_timeout: time [s] to wait for the firmware's answer and first telemetry (the
            constructor waits this long at most; :meth:`reconnect` does not wait).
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
        self._session: _Session | None = None
        # Held while the link state (_session, _link_ok, _link_message, _armed) changes as one,
        # so that a session being replaced cannot publish anything after its successor started.
        self._state_lock = threading.Lock()
        self._tx_seq = 0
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
        # The caller (not the control loop yet) waits for the first connection: a port that
        # cannot be opened or firmware that does not answer is an error here, not a status.
        session = self._start_session(self.device)
        session.settled.wait(self.handshake_timeout + SESSION_JOIN_TIMEOUT)
        if not session.live:
            session.cancel()
            if session.thread is not None:
                session.thread.join(SESSION_JOIN_TIMEOUT)
            self._closed = True
            raise BackendError(
                session.error or f"no answer from {self.device} within {self.handshake_timeout:g} s"
            )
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
            session = self._session
            waker = session.waker if session is not None else None
            if waker is not None:
                waker.notify()
        else:
            self._q_cmd = cal.clamp(self._measured_q())[0]
        self._last_step_time = now
        return self._state(now)

    def arm(self) -> None:
        """Start executing targets, from the measured pose. Waits for the firmware's ACK.

        Raises:
            BackendError: not connected (connecting, connection failed, port lost), link down,
                e-stop latched, firmware fault, or the firmware refused or did not answer (it is
                then told to disarm).
        """
        self._check_open()
        session = self._session
        if session is None or not session.live:
            raise BackendError(f"cannot arm: not connected: {self._link_message}")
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
        if not self._closed:
            self._submit(p.Disarm())
            if self._link_ok:
                self._link_message = "disarmed"

    def estop(self) -> None:
        """Emergency stop: torque off now, latched until :meth:`clear_estop`. Never raises; the
        ESTOP frame is repeated until the firmware confirms it, and sent again after every
        handshake while latched (a link that is down or still connecting gets it then)."""
        self._armed = False
        self._estop_latched = True
        self._clear_slot()
        if not self._closed:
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
        """Close the port and connect again (to ``device`` if given), without waiting: the
        session's own thread opens the port and does the handshake. Meanwhile :attr:`status`
        reports ``link_ok`` False and "connecting to ...", afterwards "connected" or why not;
        nothing is sent to the joints. The robot is disarmed afterwards and never re-armed by
        itself; an e-stop latched here stays latched and is sent to the firmware (which may never
        have received it) once the handshake is done, until :meth:`clear_estop`.

        Raises:
            BackendError: the backend is closed.
        """
        self._check_open()
        if device is not None:
            self.device = str(device)
        self._start_session(self.device)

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
        session = self._session
        if session is not None and session.live:
            cmd = self._submit(p.Estop(), max_tries=3)
            cmd.done.wait(0.15)
        with self._state_lock:
            self._closed = True
            self._armed = False
            self._link_ok = False
            self._link_message = "closed"
        self._clear_slot()
        if session is not None:
            session.cancel()
            thread = session.thread
            if thread is not None and thread is not threading.current_thread():
                thread.join(SESSION_JOIN_TIMEOUT)
        if self._saved_switch_interval is not None:
            sys.setswitchinterval(self._saved_switch_interval)
            self._saved_switch_interval = None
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
        imu = False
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
                imu = True
                orientation = tel.orientation_wxyz
                angular_velocity = _rotate(orientation, tel.gyro_rad_s)
        if not self._link_ok:
            faults += ("link_lost",)
        measured = _Measured(q, faults, battery, orientation, angular_velocity, imu)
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
            orientation_valid=m.imu,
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
        session = self._session
        if session is None or not session.alive:
            cmd.finish(None, self._link_message)
            return cmd
        session.commands.put(cmd)  # while connecting: sent once the handshake is done
        waker = session.waker
        if waker is not None:
            waker.notify()
        return cmd

    def _count(self, key: str, n: float = 1.0) -> None:
        self._counts[key] = self._counts.get(key, 0.0) + n

    # -- connection: one session per connection, in its own thread -----------------------------

    def _start_session(self, device: str) -> _Session:
        """Cancel the current session (if any) and start connecting to ``device`` in a new
        session's thread. Returns at once."""
        session = _Session(device)
        with self._state_lock:
            previous, self._session = self._session, session
            self._armed = False
            self._link_ok = False
            self._link_message = f"connecting to {device}…"
            self._telemetry = None  # the pose is whatever the new session measures
        self._clear_slot()
        if previous is not None:
            previous.cancel()  # its thread wakes now; the new one waits for it to let go
        session.thread = threading.Thread(
            target=self._session_main,
            args=(session, previous),
            name="gaitlab-serial-io",
            daemon=True,
        )
        session.thread.start()
        return session

    def _session_main(self, session: _Session, previous: _Session | None) -> None:
        """The session's thread: open, handshake, I/O loop; close the port whatever happens."""
        port: serial.SerialBase | None = None
        try:
            if previous is not None and previous.thread is not None:
                previous.thread.join(SESSION_JOIN_TIMEOUT)  # one owner of the port at a time
            try:
                port = open_port(session.device, self.baud, self.write_timeout)
                session.waker = PortWaker(port)
                with contextlib.suppress(serial.SerialException, OSError, NotImplementedError):
                    port.reset_input_buffer()
                decoder = p.FrameDecoder()
                self._tx_seq = 0
                self._handshake(port, decoder, session)
            except BackendError as exc:
                self._fail(session, str(exc))
                return
            if self._go_live(session, decoder):
                self._io_main(port, decoder, session)
        except Exception as exc:  # never die silently
            self._fail(session, f"connection failed: {type(exc).__name__}: {exc}")
        finally:
            session.live = False
            with self._state_lock:
                if self._session is session and self._link_ok:  # no "link ok" without a port
                    self._link_ok = False
                    self._armed = False
                    self._link_message = "link closed; reconnect()"
            if port is not None:
                with contextlib.suppress(Exception):
                    port.close()
            if session.waker is not None:
                session.waker.close()
            while True:
                try:
                    session.commands.get_nowait().finish(None, "link closed")
                except queue.Empty:
                    break
            session.settled.set()

    def _fail(self, session: _Session, reason: str) -> None:
        """The connection failed: the status says why (if this is still the current session)."""
        session.error = reason
        with self._state_lock:
            if self._session is session and not self._closed:
                self._link_ok = False
                self._armed = False
                self._link_message = reason
        session.settled.set()

    def _go_live(self, session: _Session, decoder: p.FrameDecoder) -> bool:
        """The handshake is done: publish the session's link (unless it was superseded)."""
        reply = session.firmware
        assert reply is not None
        with self._state_lock:
            if self._session is not session or session.stop.is_set() or self._closed:
                return False
            if self._switch_interval is not None and self._saved_switch_interval is None:
                current = sys.getswitchinterval()
                if current > self._switch_interval:
                    self._saved_switch_interval = current
                    sys.setswitchinterval(self._switch_interval)
            self._firmware = reply
            self._telemetry, self._telemetry_at = session.telemetry, session.telemetry_at
            self._decoder = decoder
            self._io = _IoState(self._clock())
            if reply.state == State.ESTOP:
                self._estop_latched = True
            estop = self._estop_latched
            self._armed = False
            self._link_ok = True
            self._link_message = (
                "e-stop latched" if estop else f"connected to {session.device}; disarmed"
            )
            session.live = True
        session.settled.set()
        if estop:
            # Pressed while the link was down or connecting: the firmware may never have got it.
            self._submit(p.Estop(), max_tries=1_000_000)
        return True

    def _handshake(
        self, port: serial.SerialBase, decoder: p.FrameDecoder, session: _Session
    ) -> None:
        """HELLO, check the answer, configure, wait for telemetry: in the session's thread,
        before its I/O loop runs. The results stay in ``session`` until :meth:`_go_live`.

        Raises:
            BackendError: no or a wrong answer, a refused configuration, a port error, or the
                session was cancelled.
        """
        device = session.device
        deadline = self._clock() + self.handshake_timeout
        reply: p.HelloReply | None = None
        next_hello = 0.0
        hellos = 0
        while reply is None:
            now = self._clock()
            if now >= deadline:
                raise BackendError(
                    f"no answer from a gaitlab firmware on {device}: no reply to HELLO after "
                    f"{hellos} tries in {self.handshake_timeout:g} s (wrong port or baud rate?)"
                )
            if now >= next_hello:
                self._write_sync(port, p.Hello(), session)
                hellos += 1
                next_hello = now + HELLO_RETRY_INTERVAL
            for frame in self._read_sync(port, decoder, min(deadline, next_hello), session):
                if isinstance(frame.message, p.HelloReply):
                    reply = frame.message
                    break
        if reply.version != p.PROTOCOL_VERSION:
            raise BackendError(
                f"the firmware on {device} speaks protocol version {reply.version}, gaitlab "
                f"speaks version {p.PROTOCOL_VERSION}: update the firmware or gaitlab"
            )
        if reply.joint_count != p.NUM_JOINTS:
            raise BackendError(
                f"the firmware on {device} drives {reply.joint_count} joints, robot "
                f"{self.model.name} has {p.NUM_JOINTS}: wrong firmware for this robot"
            )
        session.firmware = reply
        for msg in (self._configure_msg, *_calibration_messages(self.calibration)):
            code = self._request_sync(port, decoder, msg, deadline, session)
            if code != ErrorCode.OK:
                raise BackendError(
                    f"the firmware on {device} refused {msg.NAME}: {_code_name(code)}"
                )
        while session.telemetry is None:
            if self._clock() >= deadline:
                raise BackendError(f"the firmware on {device} answered but sends no telemetry")
            self._read_sync(port, decoder, min(deadline, self._clock() + 0.01), session)

    def _write_sync(self, port: serial.SerialBase, msg: p.Message, session: _Session) -> int:
        seq = self._tx_seq
        self._tx_seq = (seq + 1) & 0xFFFF
        fd = session.waker.fd if session.waker is not None else None
        try:
            written = write_all(
                port, p.encode_frame(msg, seq), self.write_timeout, fd=fd, clock=self._clock
            )
        except (serial.SerialException, OSError) as exc:
            raise BackendError(f"cannot write to {session.device}: {exc}") from None
        if not written:
            raise BackendError(f"cannot write to {session.device}: write timed out")
        return seq

    def _read_sync(
        self, port: serial.SerialBase, decoder: p.FrameDecoder, until: float, session: _Session
    ) -> list[p.Frame]:
        """Frames read until ``until`` or the first frames; telemetry is kept in ``session``."""
        out: list[p.Frame] = []
        waker = session.waker
        assert waker is not None
        while not out:
            if session.stop.is_set():
                raise BackendError(f"connection to {session.device} cancelled")
            try:
                data = port.read(4096)
            except (serial.SerialException, OSError) as exc:
                raise BackendError(f"cannot read from {session.device}: {exc}") from None
            if data:
                out = decoder.feed_frames(data)
                for frame in out:
                    if isinstance(frame.message, p.Telemetry):
                        session.telemetry, session.telemetry_at = frame.message, self._clock()
                continue
            remaining = until - self._clock()
            if remaining <= 0:
                break
            waker.wait(remaining)  # bytes, a cancellation, or the time is up
        return out

    def _request_sync(
        self,
        port: serial.SerialBase,
        decoder: p.FrameDecoder,
        msg: p.Message,
        deadline: float,
        session: _Session,
    ) -> ErrorCode | int:
        while True:  # a lossy link may need many tries; the handshake deadline bounds them
            seq = self._write_sync(port, msg, session)
            until = min(deadline, self._clock() + ACK_RETRY_INTERVAL)
            while self._clock() < until:
                for frame in self._read_sync(port, decoder, until, session):
                    m = frame.message
                    if isinstance(m, p.Ack) and m.acked_seq == seq and m.acked_type == msg.TYPE:
                        return m.error
            if self._clock() >= deadline:
                break
        raise BackendError(f"the firmware on {session.device} did not acknowledge {msg.NAME}")

    # -- the I/O thread ----------------------------------------------------------------------

    def _io_main(self, port: serial.SerialBase, decoder: p.FrameDecoder, session: _Session) -> None:
        io = self._io
        pending: dict[int, _Command] = {}
        try:
            self._io_loop(port, decoder, session, io, pending)
        except (serial.SerialException, OSError) as exc:
            self._lose_link(session, f"link lost: port error ({exc})")
        except Exception as exc:  # never die silently: report and stop streaming
            self._lose_link(session, f"link lost: I/O thread failed ({type(exc).__name__}: {exc})")
        finally:
            session.live = False
            for cmd in pending.values():
                cmd.finish(None, self._link_message)

    def _io_loop(
        self,
        port: serial.SerialBase,
        decoder: p.FrameDecoder,
        session: _Session,
        io: _IoState,
        pending: dict[int, _Command],
    ) -> None:
        clock = self._clock
        waker = session.waker
        assert waker is not None
        send = self._sender(port, session, io)
        next_heartbeat = clock()
        while not session.stop.is_set():
            now = clock()
            wake_at = min(next_heartbeat, now + 0.01)
            if pending:
                wake_at = min(
                    wake_at, min(c.sent_at for c in pending.values()) + ACK_RETRY_INTERVAL
                )
            if self._link_ok:
                wake_at = min(wake_at, self._telemetry_at + self.link_timeout)
            waker.wait(wake_at - now)
            if session.stop.is_set():
                return
            data = port.read(4096)
            now = clock()
            if data:
                io.rx_bytes += len(data)
                for frame in decoder.feed_frames(data):
                    self._on_frame(frame, now, pending, io, session)
            # Commands before the target: an e-stop overtakes everything.
            while True:
                try:
                    cmd = session.commands.get_nowait()
                except queue.Empty:
                    break
                if cmd.cancelled:  # given up by its caller (arm() timed out): never send it
                    cmd.finish(None, "cancelled")
                    continue
                for other in pending.values():
                    if other.message.TYPE in cmd.cancels:
                        other.cancelled = True
                self._transmit(send, cmd, now, pending)
            with self._slot_lock:
                raw, self._slot = self._slot, None
            if raw is not None and self._armed and self._link_ok:
                seq = send(p.Targets(q=raw))
                io.targets += 1
                if self.sent_targets.maxlen:
                    self.sent_targets.append((seq, raw))
            if now >= next_heartbeat:
                stamp = int(clock() * 1e6) & 0xFFFFFFFF
                send(p.Heartbeat(host_time_us=stamp))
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
                        self._transmit(send, cmd, now, pending)
            if self._link_ok and now - self._telemetry_at > self.link_timeout:
                silent = 1000.0 * (now - self._telemetry_at)
                self._lose_link(session, f"link lost: no telemetry for {silent:.0f} ms", hard=False)
            self._update_rates(now, io)

    def _sender(
        self, port: serial.SerialBase, session: _Session, io: _IoState
    ) -> Callable[[p.Message], int]:
        """The I/O loop's send function: frame, write, count; returns the sequence number."""
        fd = port_fd(port)
        timeout, clock = self.write_timeout, self._clock

        def send(msg: p.Message) -> int:
            seq = self._tx_seq
            self._tx_seq = (seq + 1) & 0xFFFF
            frame = p.encode_frame(msg, seq)
            if not write_all(port, frame, timeout, fd=fd, clock=clock):
                # Bytes still unwritten after write_timeout: the OS buffer stays full.
                self._count("write_timeouts")
                if self._link_ok:
                    self._lose_link(
                        session,
                        "link lost: write timed out (the firmware is not reading)",
                        hard=False,
                    )
                return seq
            io.tx_bytes += len(frame)
            io.frames_tx += 1
            return seq

        return send

    def _transmit(
        self,
        send: Callable[[p.Message], int],
        cmd: _Command,
        now: float,
        pending: dict[int, _Command],
    ) -> None:
        seq = send(cmd.message)
        cmd.tries += 1
        cmd.sent_at = now
        pending[seq] = cmd

    def _on_frame(
        self,
        frame: p.Frame,
        now: float,
        pending: dict[int, _Command],
        io: _IoState,
        session: _Session,
    ) -> None:
        msg = frame.message
        if isinstance(msg, p.Telemetry):
            self._on_telemetry(msg, now, pending, session)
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

    def _on_telemetry(
        self, tel: p.Telemetry, now: float, pending: dict[int, _Command], session: _Session
    ) -> None:
        if self._session is not session:
            return  # replaced by a reconnection: this device no longer speaks for the robot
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
            with self._state_lock:  # telemetry again on the same open port: the link is back
                if self._session is not session or self._closed:
                    return
                self._link_ok = True
                self._armed = False
                self._link_message = "link recovered; disarmed (arm again)"
            if state != State.ESTOP:
                session.commands.put(_Command(p.Disarm()))
        elif self._armed and state not in (State.ARMED, State.HOLD):
            self._armed = False
            self._clear_slot()
            why = "no targets for too long" if state == State.LIMP else "on its own"
            self._link_message = f"disarmed: the firmware went {state.name} ({why})"

    def _lose_link(self, session: _Session, message: str, *, hard: bool = True) -> None:
        """Declare the link lost (``hard``: the port is gone, only a reconnection helps)."""
        with self._state_lock:
            if self._session is not session or self._closed:
                return  # a replaced session's trouble is no news about the current link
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
    imu: bool
    """The orientation and angular velocity come from a valid IMU reading."""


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
