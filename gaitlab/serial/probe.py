"""A bare protocol client for the conformance suite: frames out, every frame in with its time.

Unlike :class:`~gaitlab.serial.link.SerialLink` it has no policy (no retries of its own, no
heartbeats, no watchdog): the suite decides every byte it sends, including broken ones. A reader
thread timestamps each received frame (monotonic [s]) so that timing rules measure the device,
not the suite's own pauses.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable

import serial

from gaitlab.serial import messages as m
from gaitlab.serial.codes import ErrorCode
from gaitlab.serial.framing import Frame, FrameDecoder, encode_frame
from gaitlab.serial.port import PortWaker, open_port, port_fd, write_all

__all__ = ["Probe", "Received"]

Received = tuple[float, Frame]
"""(monotonic receive time [s], frame)."""


class Probe:
    """Opens ``device`` and logs every frame the device sends.

    Raises:
        BackendError: the port cannot be opened.
    """

    def __init__(self, device: str, baud: int, *, write_timeout: float = 0.1) -> None:
        self.port = open_port(device, baud, write_timeout)
        with contextlib.suppress(serial.SerialException, OSError, NotImplementedError):
            self.port.reset_input_buffer()
        self._fd = port_fd(self.port)
        self._write_timeout = write_timeout
        self._waker = PortWaker(self.port)
        self.decoder = FrameDecoder()
        self.log: list[Received] = []
        """Every frame received, in order."""
        self.sent: dict[int, tuple[float, m.Message]] = {}
        """seq -> (send time, message) of every frame sent with :meth:`send`."""
        self.seq = 0
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self.error: str | None = None
        self._thread = threading.Thread(target=self._read, name="gaitlab-probe", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._waker.notify()
        self._thread.join(2.0)
        self._waker.close()
        with contextlib.suppress(Exception):
            self.port.close()

    def _read(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.port.read(4096)
            except (serial.SerialException, OSError) as exc:
                self.error = f"port error: {exc}"
                return
            if not data:
                self._waker.wait(0.05)
                continue
            now = time.monotonic()
            frames = self.decoder.feed_frames(data)
            if frames:
                with self._cond:
                    self.log.extend((now, f) for f in frames)
                    self._cond.notify_all()

    # -- sending -----------------------------------------------------------------------------

    def write(self, data: bytes) -> None:
        """Write raw bytes (broken frames too)."""
        if not write_all(self.port, data, self._write_timeout, fd=self._fd):
            raise TimeoutError("the device does not read (write timed out)")

    def send(self, msg: m.Message, *, seq: int | None = None) -> int:
        """Send ``msg`` with the next sequence number (or ``seq``, for the sequence rules)."""
        if seq is None:
            seq, self.seq = self.seq, (self.seq + 1) & 0xFFFF
        self.sent[seq] = (time.monotonic(), msg)
        self.write(encode_frame(msg, seq))
        return seq

    # -- receiving ---------------------------------------------------------------------------

    def mark(self) -> int:
        """A position in :attr:`log`: wait for frames received after it."""
        with self._cond:
            return len(self.log)

    def wait_for(
        self, predicate: Callable[[m.Message], bool], timeout: float, *, since: int
    ) -> Received | None:
        """The first frame after ``since`` whose message satisfies ``predicate``, waiting up to
        ``timeout`` [s]; None if none came."""
        deadline = time.monotonic() + timeout
        i = since
        with self._cond:
            while True:
                while i < len(self.log):
                    if predicate(self.log[i][1].message):
                        return self.log[i]
                    i += 1
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._cond.wait(remaining)

    def telemetry(self, timeout: float = 0.5, *, since: int | None = None) -> m.Telemetry | None:
        """The first TELEMETRY after ``since`` (default: from now on)."""
        got = self.wait_for(
            lambda msg: isinstance(msg, m.Telemetry),
            timeout,
            since=self.mark() if since is None else since,
        )
        return got[1].message if got else None  # type: ignore[return-value]

    def request(
        self, msg: m.Message, *, timeout: float = 0.3, tries: int = 3
    ) -> ErrorCode | int | None:
        """Send a command until its ACK comes (a new seq each try); the code, or None."""
        for _ in range(tries):
            since = self.mark()
            seq = self.send(msg)
            got = self.wait_for(
                lambda r, s=seq: (
                    isinstance(r, m.Ack) and r.acked_seq == s and r.acked_type == msg.TYPE
                ),
                timeout,
                since=since,
            )
            if got is not None:
                return got[1].message.error  # type: ignore[union-attr]
        return None

    def telemetry_between(self, start: float, end: float) -> list[tuple[float, m.Telemetry]]:
        """(receive time, TELEMETRY) received in [start, end]."""
        with self._cond:
            return [
                (t, f.message)
                for t, f in self.log
                if start <= t <= end and isinstance(f.message, m.Telemetry)
            ]


def _acks(reply: m.Message, type_id: int, seq: int) -> bool:
    return isinstance(reply, m.Ack) and reply.acked_seq == seq and reply.acked_type == type_id
