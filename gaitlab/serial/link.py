"""The host's end of the serial link: sessions, the I/O thread, acknowledgements, statistics.

:class:`SerialLink` speaks the protocol with one firmware; it knows nothing of the robot model
(the backend adapter, :mod:`gaitlab.serial.backend`, converts angles and owns the calibration):

* Each connection is a session whose own thread opens the port, does the handshake (HELLO, then
  the setup messages, each acknowledged, then the first TELEMETRY) and runs the I/O loop.
  :meth:`~SerialLink.connect` returns at once; :attr:`~SerialLink.message` says "connecting
  to ...", then "connected" or why not. A session that is no longer current never changes the
  link's state again.
* The I/O thread owns the port: it sends each new target once (a one-slot mailbox: only the
  newest is ever sent, so if the control loop stalls the firmware's watchdog sees silence),
  heartbeats, and commands (retransmitted with a new seq until acknowledged), reads telemetry
  continuously and keeps the statistics. A thread, not a process: the producer of the targets
  runs in this interpreter anyway; the link lowers :func:`sys.setswitchinterval` to 0.2 ms while
  open, which brought 300 Hz send jitter next to a CPU-busy thread from ~5 ms to ~0.2 ms here.
* Telemetry watchdog: no telemetry for ``link_timeout`` and the link is lost: streaming stops
  and the link disarms itself. A port error (unplugged adapter) does the same, never raising.
  Whatever happened, it is disarmed afterwards; an e-stop latched here is sent again after every
  handshake until :meth:`~SerialLink.clear_estop`.
"""

from __future__ import annotations

import sys
import threading
import time
from collections import deque
from collections.abc import Callable

import numpy as np

from gaitlab.backends.base import BackendError
from gaitlab.serial import codes as c
from gaitlab.serial import messages as m
from gaitlab.serial.codes import ErrorCode, State, code_name
from gaitlab.serial.framing import FrameDecoder
from gaitlab.serial.session import (
    ACK_RETRIES,
    ACK_RETRY_INTERVAL,
    SESSION_JOIN_TIMEOUT,
    Command,
    IoCounts,
    Session,
    SessionIO,
)

__all__ = ["BITS_PER_BYTE", "SerialLink"]

RTT_WINDOW = 2000
"""Round-trip samples kept for the percentiles."""

BITS_PER_BYTE = 10
"""UART 8N1."""


class SerialLink(SessionIO):
    """A session with one firmware over a serial port (or a pty, or a pyserial URL).

    Args:
        device: port name or pyserial URL.
        baud: baud rate (ignored by USB-CDC and ptys; used for the wire-load statistics).
        setup: the messages sent, each acknowledged OK, after every handshake (CONFIGURE,
            SET_LIMITS, SET_REST); replace it with :meth:`set_setup`.
        link_timeout: no telemetry for this long [s] -> link lost.
        handshake_timeout: time [s] to wait for HELLO_REPLY, the setup and the first telemetry.
        write_timeout: write timeout [s] (small and positive).
        heartbeat_rate: heartbeats per second [Hz].
        switch_interval: :func:`sys.setswitchinterval` [s] while open, if lower than the current.
        keep_sent_targets: remember the last N targets sent in :attr:`sent_targets`.
    """

    def __init__(
        self,
        device: str,
        *,
        baud: int,
        setup: tuple[m.Message, ...],
        link_timeout: float,
        handshake_timeout: float = 2.0,
        write_timeout: float = 0.02,
        heartbeat_rate: float = 50.0,
        switch_interval: float | None = 2e-4,
        keep_sent_targets: int = 0,
    ) -> None:
        self.device = str(device)
        self.baud = int(baud)
        self.setup = tuple(setup)
        self.link_timeout = float(link_timeout)
        self.handshake_timeout = float(handshake_timeout)
        self.write_timeout = float(write_timeout)
        self._heartbeat_period = 1.0 / heartbeat_rate
        self._switch_interval = switch_interval
        self._saved_switch_interval: float | None = None
        self._clock = time.monotonic
        self.closed = False
        self._session: Session | None = None
        # Held while the link state (_session, link_ok, message, armed) changes as one, so that
        # a session being replaced cannot publish anything after its successor started.
        self._state_lock = threading.Lock()
        self._tx_seq = 0
        self._slot_lock = threading.Lock()
        self._slot: tuple[int, ...] | None = None
        self.sent_targets: deque[tuple[int, tuple[int, ...]]] = deque(
            maxlen=max(0, int(keep_sent_targets))
        )
        """(seq, raw int16 servo targets) of the last targets sent (``keep_sent_targets``)."""
        # Shared with the I/O thread: replaced as whole references.
        self.telemetry: m.Telemetry | None = None
        self.telemetry_at = 0.0
        self.firmware: m.HelloReply | None = None
        self.link_ok = False
        self.message = "not connected"
        self.armed = False
        self.estop_latched = False
        self._counts: dict[str, float] = {}
        self._decoder = FrameDecoder()
        self._io = IoCounts(self._clock())
        self._fault_counts: dict[str, int] = {}
        self._rtt_ms: deque[float] = deque(maxlen=RTT_WINDOW)

    # -- the control side --------------------------------------------------------------------

    def connect(self, device: str | None = None) -> Session:
        """Cancel the current session (if any) and start connecting (to ``device`` if given) in
        a new session's thread. Returns at once, disarmed."""
        if device is not None:
            self.device = str(device)
        session = Session(self.device)
        with self._state_lock:
            previous, self._session = self._session, session
            self.armed = False
            self.link_ok = False
            self.message = f"connecting to {self.device}…"
            self.telemetry = None  # the pose is whatever the new session measures
        self.clear_targets()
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

    def wait_connected(self, session: Session) -> None:
        """Wait for ``session``'s handshake (the constructor of a backend does).

        Raises:
            BackendError: it failed (the link is closed then).
        """
        session.settled.wait(self.handshake_timeout + SESSION_JOIN_TIMEOUT)
        if not session.live:
            session.cancel()
            if session.thread is not None:
                session.thread.join(SESSION_JOIN_TIMEOUT)
            self.closed = True
            raise BackendError(
                session.error or f"no answer from {self.device} within {self.handshake_timeout:g} s"
            )

    @property
    def live(self) -> bool:
        """The current session completed its handshake and runs its I/O loop."""
        session = self._session
        return session is not None and session.live

    def send_targets(self, raw: tuple[int, ...]) -> None:
        """Leave raw servo targets in the mailbox (replacing one not yet sent: counted)."""
        with self._slot_lock:
            if self._slot is not None:
                self._count("targets_overwritten")
            self._slot = raw
        session = self._session
        if session is not None and session.waker is not None:
            session.waker.notify()

    def clear_targets(self) -> None:
        with self._slot_lock:
            self._slot = None

    def submit(
        self,
        message: m.Message,
        *,
        max_tries: int = ACK_RETRIES,
        on_ack: Callable[[ErrorCode | int], None] | None = None,
        cancel: tuple[int, ...] = (),
    ) -> Command:
        """Queue a command for the I/O thread (while connecting: sent after the handshake)."""
        cmd = Command(message, max_tries=max_tries, on_ack=on_ack, cancels=cancel)
        session = self._session
        if session is None or not session.alive:
            cmd.finish(None, self.message)
            return cmd
        session.commands.put(cmd)
        if session.waker is not None:
            session.waker.notify()
        return cmd

    def arm(self, ack_timeout: float) -> None:
        """ARM and wait for the ACK.

        Raises:
            BackendError: not connected, link down, e-stop latched, firmware fault, or refused
                or unanswered (the firmware is then told to disarm).
        """
        if not self.live:
            raise BackendError(f"cannot arm: not connected: {self.message}")
        if not self.link_ok:
            raise BackendError(f"cannot arm: {self.message}")
        if self.estop_latched:
            raise BackendError("cannot arm: the e-stop is latched; clear it first")
        tel = self.telemetry
        if tel is not None and tel.state == State.FAULT:
            faults = ", ".join(c.fault_names(tel.faults)) or "unknown"
            raise BackendError(f"cannot arm: the firmware reports a fault ({faults})")
        if self.armed:
            return
        cmd = self.submit(m.Arm())
        if not cmd.done.wait(ack_timeout + ACK_RETRY_INTERVAL):
            cmd.cancelled = True
        if cmd.code != ErrorCode.OK:
            self.submit(m.Disarm())
            raise BackendError(f"the firmware did not arm: {cmd.reason(ack_timeout)}")
        self.armed = True
        self.message = "armed"

    def disarm(self) -> None:
        """Stop streaming; the firmware parks slowly at the rest pose, then removes torque."""
        self.armed = False
        self.clear_targets()
        if not self.closed:
            self.submit(m.Disarm())
            if self.link_ok:
                self.message = "disarmed"

    def estop(self) -> None:
        """Latch the e-stop here and repeat ESTOP until the firmware confirms. Never raises."""
        self.armed = False
        self.estop_latched = True
        self.clear_targets()
        if not self.closed:
            self.submit(m.Estop(), max_tries=1_000_000)

    def clear_estop(self) -> None:
        """Send CLEAR; the latch here is released once the firmware acknowledges it OK.

        Raises:
            BackendError: the link is down.
        """
        if not self.link_ok:
            raise BackendError(f"cannot clear the e-stop: {self.message}")

        def on_ack(code: ErrorCode | int) -> None:
            if code == ErrorCode.OK:
                self.estop_latched = False
                self.message = "e-stop cleared; disarmed"
            else:
                self.message = f"e-stop not cleared: {code_name(code)}"

        self.submit(m.ClearEstop(), on_ack=on_ack, cancel=(m.Estop.TYPE,))

    @property
    def rtt_samples_ms(self) -> list[float]:
        """The recent heartbeat round-trip times [ms], oldest first (up to 2000)."""
        return list(self._rtt_ms)

    @property
    def stats(self) -> dict[str, float]:
        """Link statistics (serial_protocol.md, section 8, lists the keys)."""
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
        if self.telemetry is not None:
            out["telemetry_age_ms"] = 1000.0 * (self._clock() - self.telemetry_at)
            out["mcu_rx_errors"] = float(self.telemetry.rx_errors)
        for name, n in self._fault_counts.items():
            out[f"fault_{name}"] = float(n)
        capacity = self.baud / BITS_PER_BYTE
        out["wire_load_tx_pct"] = 100.0 * out.get("tx_bytes_per_s", 0.0) / capacity
        out["wire_load_rx_pct"] = 100.0 * out.get("rx_bytes_per_s", 0.0) / capacity
        return out

    def close(self) -> None:
        """Send an e-stop (if the link allows), stop the I/O thread, close the port. Idempotent."""
        if self.closed:
            return
        session = self._session
        if session is not None and session.live:
            self.submit(m.Estop(), max_tries=3).done.wait(0.15)
        with self._state_lock:
            self.closed = True
            self.armed = False
            self.link_ok = False
            self.message = "closed"
        self.clear_targets()
        if session is not None:
            session.cancel()
            thread = session.thread
            if thread is not None and thread is not threading.current_thread():
                thread.join(SESSION_JOIN_TIMEOUT)
        if self._saved_switch_interval is not None:
            sys.setswitchinterval(self._saved_switch_interval)
            self._saved_switch_interval = None

    def _count(self, key: str, n: float = 1.0) -> None:
        self._counts[key] = self._counts.get(key, 0.0) + n
