"""The session thread of :class:`~gaitlab.serial.link.SerialLink`: open the port, handshake,
then the I/O loop, all in one thread that owns the port.

Kept apart from the control side of the link (``link.py``) only for size: :class:`SessionIO`
is the half of :class:`~gaitlab.serial.link.SerialLink` that runs in the session's thread and
shares its state (replaced as whole references, or changed under ``_state_lock``).
"""

from __future__ import annotations

import contextlib
import queue
import sys
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import serial

from gaitlab.backends.base import BackendError
from gaitlab.realtime import raise_thread_priority
from gaitlab.serial import codes as c
from gaitlab.serial import messages as m
from gaitlab.serial.codes import ErrorCode, State, code_name
from gaitlab.serial.framing import Frame, FrameDecoder, encode_frame
from gaitlab.serial.port import PortWaker, open_port, port_fd, write_all

__all__ = ["ACK_RETRIES", "ACK_RETRY_INTERVAL", "Command", "IoCounts", "Session", "SessionIO"]

ACK_RETRY_INTERVAL = 0.05
"""A command not acknowledged within this time [s] is sent again (with a new sequence number)."""

HELLO_RETRY_INTERVAL = 0.2
"""HELLO is repeated this often [s] during the handshake."""

SESSION_JOIN_TIMEOUT = 2.0
"""A new session waits at most this long [s] for the previous one's thread to let go of the
port (its waits wake at once on cancellation; writes are bounded by ``write_timeout``)."""
IO_RT_PRIORITY = 9
"""SCHED_FIFO priority of the link's I/O thread where allowed (the control loop has 10)."""
IO_NICENESS = -10
"""Niceness asked for instead, where real-time priority is not allowed."""


ACK_RETRIES = 6
"""A command is sent at most this many times (the e-stop: until confirmed)."""


@dataclass
class Command:
    """A host message waiting for its ACK (``done`` is set once answered or given up)."""

    message: m.Message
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

    def reason(self, timeout: float) -> str:
        """Why it did not succeed, for an error message."""
        if self.error:
            return self.error
        return f"no answer within {timeout:g} s" if self.code is None else code_name(self.code)


@dataclass(eq=False)
class Session:
    """One connection. A reconnection cancels it and starts another; a session that is no
    longer the link's current one never changes the link's state again."""

    device: str
    commands: queue.SimpleQueue[Command] = field(default_factory=queue.SimpleQueue)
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
    firmware: m.HelloReply | None = None
    telemetry: m.Telemetry | None = None
    telemetry_at: float = 0.0

    def cancel(self) -> None:
        self.stop.set()
        if self.waker is not None:
            self.waker.notify()

    @property
    def alive(self) -> bool:
        return self.thread is not None and self.thread.is_alive()


@dataclass
class IoCounts:
    """Counters owned by the I/O thread, and the 1 s window the rates come from."""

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


class SessionIO:
    """The session thread's half of :class:`~gaitlab.serial.link.SerialLink`."""

    device: str
    baud: int
    setup: tuple[m.Message, ...]
    link_timeout: float
    handshake_timeout: float
    write_timeout: float
    closed: bool
    link_ok: bool
    armed: bool
    estop_latched: bool
    message: str
    telemetry: m.Telemetry | None
    telemetry_at: float
    firmware: m.HelloReply | None
    sent_targets: deque[tuple[int, tuple[int, ...]]]
    _session: Session | None
    _state_lock: threading.Lock
    _slot_lock: threading.Lock
    _slot: tuple[int, ...] | None
    _tx_seq: int
    _decoder: FrameDecoder
    _io: IoCounts
    _counts: dict[str, float]
    _fault_counts: dict[str, int]
    _rtt_ms: deque[float]
    _heartbeat_period: float
    _switch_interval: float | None
    _saved_switch_interval: float | None
    _clock: Callable[[], float]

    def _session_main(self, session: Session, previous: Session | None) -> None:
        """The session's thread: open, handshake, I/O loop; close the port whatever happens."""
        # The link's watchdogs (100 ms) must not starve behind a browser on the same machine
        # (chromium raises its GPU process's priority): as the control thread does, ask for a
        # real-time priority where allowed (just below the control loop's), else a lower nice.
        raise_thread_priority(IO_RT_PRIORITY, IO_NICENESS)
        port: serial.SerialBase | None = None
        try:
            if previous is not None and previous.thread is not None:
                previous.thread.join(SESSION_JOIN_TIMEOUT)  # one owner of the port at a time
            try:
                port = open_port(session.device, self.baud, self.write_timeout)
                session.waker = PortWaker(port)
                with contextlib.suppress(serial.SerialException, OSError, NotImplementedError):
                    port.reset_input_buffer()
                decoder = FrameDecoder()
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
                if self._session is session and self.link_ok:  # no "link ok" without a port
                    self.link_ok = False
                    self.armed = False
                    self.message = "link closed; reconnect()"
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

    def _fail(self, session: Session, reason: str) -> None:
        """The connection failed: the status says why (if this is still the current session)."""
        session.error = reason
        with self._state_lock:
            if self._session is session and not self.closed:
                self.link_ok = False
                self.armed = False
                self.message = reason
        session.settled.set()

    def _go_live(self, session: Session, decoder: FrameDecoder) -> bool:
        """The handshake is done: publish the session's link (unless it was superseded)."""
        reply = session.firmware
        assert reply is not None
        with self._state_lock:
            if self._session is not session or session.stop.is_set() or self.closed:
                return False
            if self._switch_interval is not None and self._saved_switch_interval is None:
                current = sys.getswitchinterval()
                if current > self._switch_interval:
                    self._saved_switch_interval = current
                    sys.setswitchinterval(self._switch_interval)
            self.firmware = reply
            self.telemetry, self.telemetry_at = session.telemetry, session.telemetry_at
            self._decoder = decoder
            self._io = IoCounts(self._clock())
            if reply.state == State.ESTOP:
                self.estop_latched = True
            estop = self.estop_latched
            self.armed = False
            self.link_ok = True
            self.message = "e-stop latched" if estop else f"connected to {session.device}; disarmed"
            session.live = True
        session.settled.set()
        if estop:
            # Pressed while the link was down or connecting: the firmware may never have got it.
            self.submit(m.Estop(), max_tries=1_000_000)
        return True

    def _handshake(self, port: serial.SerialBase, decoder: FrameDecoder, session: Session) -> None:
        """HELLO, check the answer, configure, wait for telemetry: in the session's thread,
        before its I/O loop runs. The results stay in ``session`` until :meth:`_go_live`.

        Raises:
            BackendError: no or a wrong answer, a refused configuration, a port error, or the
                session was cancelled.
        """
        device = session.device
        deadline = self._clock() + self.handshake_timeout
        reply: m.HelloReply | None = None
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
                self._write_sync(port, m.Hello(), session)
                hellos += 1
                next_hello = now + HELLO_RETRY_INTERVAL
            for frame in self._read_sync(port, decoder, min(deadline, next_hello), session):
                if isinstance(frame.message, m.HelloReply):
                    reply = frame.message
                    break
        if reply.version != c.PROTOCOL_VERSION:
            raise BackendError(
                f"the firmware on {device} speaks protocol version {reply.version}, gaitlab "
                f"speaks version {c.PROTOCOL_VERSION}: update the firmware or gaitlab"
            )
        if reply.joint_count != c.NUM_JOINTS:
            raise BackendError(
                f"the firmware on {device} drives {reply.joint_count} joints, gaitlab drives "
                f"{c.NUM_JOINTS}: wrong firmware for this robot"
            )
        session.firmware = reply
        for msg in self.setup:
            code = self._request_sync(port, decoder, msg, deadline, session)
            if code != ErrorCode.OK:
                raise BackendError(
                    f"the firmware on {device} refused {msg.NAME}: {code_name(code)}"
                )
        while session.telemetry is None:
            if self._clock() >= deadline:
                raise BackendError(f"the firmware on {device} answered but sends no telemetry")
            self._read_sync(port, decoder, min(deadline, self._clock() + 0.01), session)

    def _write_sync(self, port: serial.SerialBase, msg: m.Message, session: Session) -> int:
        seq = self._tx_seq
        self._tx_seq = (seq + 1) & 0xFFFF
        fd = session.waker.fd if session.waker is not None else None
        try:
            written = write_all(
                port, encode_frame(msg, seq), self.write_timeout, fd=fd, clock=self._clock
            )
        except (serial.SerialException, OSError) as exc:
            raise BackendError(f"cannot write to {session.device}: {exc}") from None
        if not written:
            raise BackendError(f"cannot write to {session.device}: write timed out")
        return seq

    def _read_sync(
        self, port: serial.SerialBase, decoder: FrameDecoder, until: float, session: Session
    ) -> list[Frame]:
        """Frames read until ``until`` or the first frames; telemetry is kept in ``session``."""
        out: list[Frame] = []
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
                    if isinstance(frame.message, m.Telemetry):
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
        decoder: FrameDecoder,
        msg: m.Message,
        deadline: float,
        session: Session,
    ) -> ErrorCode | int:
        while True:  # a lossy link may need many tries; the handshake deadline bounds them
            seq = self._write_sync(port, msg, session)
            until = min(deadline, self._clock() + ACK_RETRY_INTERVAL)
            while self._clock() < until:
                for frame in self._read_sync(port, decoder, until, session):
                    got = frame.message
                    if (
                        isinstance(got, m.Ack)
                        and got.acked_seq == seq
                        and got.acked_type == msg.TYPE
                    ):
                        return got.error
            if self._clock() >= deadline:
                break
        raise BackendError(f"the firmware on {session.device} did not acknowledge {msg.NAME}")

    # -- the I/O thread ----------------------------------------------------------------------

    def _io_main(self, port: serial.SerialBase, decoder: FrameDecoder, session: Session) -> None:
        io = self._io
        pending: dict[int, Command] = {}
        try:
            self._io_loop(port, decoder, session, io, pending)
        except (serial.SerialException, OSError) as exc:
            self._lose_link(session, f"link lost: port error ({exc})")
        except Exception as exc:  # never die silently: report and stop streaming
            self._lose_link(session, f"link lost: I/O thread failed ({type(exc).__name__}: {exc})")
        finally:
            session.live = False
            for cmd in pending.values():
                cmd.finish(None, self.message)

    def _io_loop(
        self,
        port: serial.SerialBase,
        decoder: FrameDecoder,
        session: Session,
        io: IoCounts,
        pending: dict[int, Command],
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
            if self.link_ok:
                wake_at = min(wake_at, self.telemetry_at + self.link_timeout)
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
            if raw is not None and self.armed and self.link_ok:
                seq = send(m.Targets(q=raw))
                io.targets += 1
                if self.sent_targets.maxlen:
                    self.sent_targets.append((seq, raw))
            if now >= next_heartbeat:
                stamp = int(clock() * 1e6) & 0xFFFFFFFF
                send(m.Heartbeat(host_time_us=stamp))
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
            if self.link_ok and now - self.telemetry_at > self.link_timeout:
                silent = 1000.0 * (now - self.telemetry_at)
                self._lose_link(session, f"link lost: no telemetry for {silent:.0f} ms", hard=False)
            self._update_rates(now, io)

    def _sender(
        self, port: serial.SerialBase, session: Session, io: IoCounts
    ) -> Callable[[m.Message], int]:
        """The I/O loop's send function: frame, write, count; returns the sequence number."""
        fd = port_fd(port)
        timeout, clock = self.write_timeout, self._clock

        def send(msg: m.Message) -> int:
            seq = self._tx_seq
            self._tx_seq = (seq + 1) & 0xFFFF
            frame = encode_frame(msg, seq)
            if not write_all(port, frame, timeout, fd=fd, clock=clock):
                # Bytes still unwritten after write_timeout: the OS buffer stays full.
                self._count("write_timeouts")
                if self.link_ok:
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
        send: Callable[[m.Message], int],
        cmd: Command,
        now: float,
        pending: dict[int, Command],
    ) -> None:
        seq = send(cmd.message)
        cmd.tries += 1
        cmd.sent_at = now
        pending[seq] = cmd

    def _on_frame(
        self,
        frame: m.Frame,
        now: float,
        pending: dict[int, Command],
        io: IoCounts,
        session: Session,
    ) -> None:
        msg = frame.message
        if isinstance(msg, m.Telemetry):
            self._on_telemetry(msg, now, pending, session)
            io.telemetry += 1
        elif isinstance(msg, m.HeartbeatReply):
            rtt_us = (int(now * 1e6) - msg.host_time_us) & 0xFFFFFFFF
            if rtt_us < 10_000_000:
                self._rtt_ms.append(rtt_us / 1000.0)
        elif isinstance(msg, m.Ack):
            cmd = pending.get(msg.acked_seq)
            if cmd is not None and msg.acked_type == cmd.message.TYPE:
                del pending[msg.acked_seq]
                if msg.code != ErrorCode.OK:
                    self._count("nacks")
                cmd.finish(msg.error)

    def _on_telemetry(
        self, tel: m.Telemetry, now: float, pending: dict[int, Command], session: Session
    ) -> None:
        if self._session is not session:
            return  # replaced by a reconnection: this device no longer speaks for the robot
        self.telemetry, self.telemetry_at = tel, now
        for name in c.fault_names(tel.faults):
            self._fault_counts[name] = self._fault_counts.get(name, 0) + 1
        state = State(tel.state)
        if state == State.ESTOP:
            self.estop_latched = True
            self.armed = False
            for cmd in list(pending.values()):
                if isinstance(cmd.message, m.Estop):
                    cmd.cancelled = True  # confirmed by the telemetry
        if not self.link_ok:
            with self._state_lock:  # telemetry again on the same open port: the link is back
                if self._session is not session or self.closed:
                    return
                self.link_ok = True
                self.armed = False
                self.message = "link recovered; disarmed (arm again)"
            if state != State.ESTOP:
                session.commands.put(Command(m.Disarm()))
        elif self.armed and state not in (State.ARMED, State.HOLD):
            self.armed = False
            self.clear_targets()
            why = "no targets for too long" if state == State.LIMP else "on its own"
            self.message = f"disarmed: the firmware went {state.name} ({why})"

    def _lose_link(self, session: Session, message: str, *, hard: bool = True) -> None:
        """Declare the link lost (``hard``: the port is gone, only a reconnection helps)."""
        with self._state_lock:
            if self._session is not session or self.closed:
                return  # a replaced session's trouble is no news about the current link
            if self.link_ok or hard:
                self._count("link_losses")
            self.link_ok = False
            self.armed = False
            self.clear_targets()
            self.message = message + ("; reconnect()" if hard else "")

    def _update_rates(self, now: float, io: IoCounts) -> None:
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
