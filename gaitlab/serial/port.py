"""The port under the serial backend: opening it, waking its reader, writing frames.

Kept apart from :mod:`gaitlab.serial.link` (the session, the I/O thread): these
are the few places where pyserial's own behaviour matters.

* :func:`write_all` decides a write timeout by the bytes left unwritten, not by the time the
  call took. pyserial 3.5's ``write_timeout`` also raises after a *complete* write when the call
  lasted longer than the timeout, i.e. whenever the writing thread was descheduled or waited for
  the GIL around ``os.write``: measured here with two CPU-bound processes and a busy Python
  thread, 2 to 10 such spurious timeouts per 30 s on a healthy pty (``out_waiting`` 0 every
  time), each of which declared the link lost and disarmed the robot.
* :class:`PortWaker` lets another thread (or a cancelled connection) wake the thread that
  waits for bytes on the port.
"""

from __future__ import annotations

import contextlib
import os
import select
import threading
import time
from collections.abc import Callable

import serial

from gaitlab.backends.base import BackendError

__all__ = ["POLL_INTERVAL", "PortWaker", "open_port", "port_fd", "write_all"]

POLL_INTERVAL = 1e-3
"""Read polling period [s] for ports without a file descriptor (URL handlers, Windows)."""


def open_port(device: str, baud: int, write_timeout: float) -> serial.SerialBase:
    """Open ``device`` (a port name or a pyserial URL) for non-blocking reads.

    Raises:
        BackendError: the port cannot be opened.
    """
    try:
        port = serial.serial_for_url(device, baudrate=baud, timeout=0, write_timeout=write_timeout)
    except (serial.SerialException, OSError, ValueError) as exc:
        raise BackendError(f"cannot open serial port {device}: {exc}") from None
    fd = port_fd(port)
    if fd is not None:
        os.set_blocking(fd, False)  # write_all() must never block in os.write
    return port


def port_fd(port: serial.SerialBase) -> int | None:
    """The port's file descriptor, or None (URL handlers, Windows)."""
    try:
        fd = port.fileno()
    except (AttributeError, NotImplementedError, OSError, ValueError):
        return None
    return fd if isinstance(fd, int) and fd >= 0 else None


def write_all(
    port: serial.SerialBase,
    data: bytes,
    timeout: float,
    *,
    fd: int | None = None,
    clock: Callable[[], float] = time.monotonic,
) -> bool:
    """Write ``data``; False if part of it could still not be written ``timeout`` [s] after the
    OS output buffer first refused bytes (the other end is not reading). A thread descheduled
    during the write is no timeout. ``fd``: the port's (non-blocking) file descriptor; without
    one, pyserial's ``write`` and its timeout are used.

    Raises:
        OSError, serial.SerialException: the port failed (unplugged adapter).
    """
    if fd is None:
        try:
            port.write(data)
        except serial.SerialTimeoutException:
            return False
        return True
    view = memoryview(data)
    deadline: float | None = None
    while view:
        try:
            written = os.write(fd, view)
        except BlockingIOError:
            written = 0
        view = view[written:]
        if not view:
            break
        now = clock()
        if deadline is None:
            deadline = now + timeout
        elif now >= deadline:
            return False
        select.select([], [fd], [], deadline - now)
    return True


class PortWaker:
    """Lets other threads wake the thread that waits for bytes on the port."""

    def __init__(self, port: serial.SerialBase) -> None:
        self.fd = port_fd(port)
        self._event = threading.Event()
        self._lock = threading.Lock()  # notify() from any thread never writes to a closed fd
        self._r = self._w = -1
        if self.fd is not None:
            self._r, self._w = os.pipe()
            os.set_blocking(self._r, False)
            os.set_blocking(self._w, False)

    def notify(self) -> None:
        with self._lock:
            if self._w >= 0:
                with contextlib.suppress(OSError):
                    os.write(self._w, b"\x01")
                return
        self._event.set()

    def wait(self, timeout: float) -> None:
        """Until bytes arrive on the port, :meth:`notify` is called, or ``timeout`` [s]."""
        timeout = max(0.0, timeout)
        if self.fd is None or self._r < 0:
            self._event.wait(min(timeout, POLL_INTERVAL))
            self._event.clear()
            return
        ready, _, _ = select.select([self.fd, self._r], [], [], timeout)
        if self._r in ready:
            with contextlib.suppress(OSError):
                os.read(self._r, 4096)

    def close(self) -> None:
        """Close the pipe (by the waiting thread, once it no longer waits). Idempotent."""
        with self._lock:
            for fd in (self._r, self._w):
                if fd >= 0:
                    with contextlib.suppress(OSError):
                        os.close(fd)
            self._r = self._w = -1
