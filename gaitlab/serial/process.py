"""Running an emulator until it is told to stop: in this process (``gaitlab emulate``) or in a
process of its own (benchmarks, soak, tests: a microcontroller is another CPU, and in the host's
process it would compete for the GIL with the link's I/O thread and distort the round trips).

The emulator's pty path is the first line of stdout, as the native C firmware prints it.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
from collections.abc import Iterator
from typing import Any

from gaitlab.backends.base import BackendError
from gaitlab.realtime import freeze_heap
from gaitlab.serial.emulator import FirmwareEmulator

__all__ = ["device_process", "emulator_process", "run_until_signalled"]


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


def run_until_signalled(emulator: FirmwareEmulator, *, banner: str = "") -> dict[str, float]:
    """Start ``emulator``, print its device path as the first stdout line (and ``banner`` with
    the path on stderr), run until Ctrl-C or SIGTERM, stop it; return its statistics."""
    done = threading.Event()
    previous = signal.signal(signal.SIGTERM, lambda *_: done.set())
    try:
        freeze_heap()  # a full collection of this heap stalled the firmware loop for ~110 ms
        with _stdout_to_stderr():  # PyBullet prints to the C-level stdout: keep line 1 ours
            emulator.start()
        print(emulator.device, flush=True)
        if banner:
            print(f"{banner} on {emulator.device}; Ctrl-C to stop", file=sys.stderr, flush=True)
        with contextlib.suppress(KeyboardInterrupt):
            while not done.wait(0.5):
                pass
    finally:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not interrupt this
        emulator.stop()
        signal.signal(signal.SIGTERM, previous)
    return emulator.stats


@contextlib.contextmanager
def emulator_process(robot: str, **options: Any) -> Iterator[str]:
    """Run a :class:`FirmwareEmulator` for ``robot`` in its own process; yield its pty path.

    ``options``: keyword arguments of :class:`FirmwareEmulator` that JSON can carry (``baud``,
    ``defects``, ``stall_once``, ...). The process gets SIGINT on exit (and SIGKILL if it does
    not end within 5 s).

    Raises:
        BackendError: the emulator did not start.
    """
    command = [sys.executable, "-m", "gaitlab.serial.process", robot, json.dumps(options)]
    with device_process(command, what="the emulator process") as device:
        yield device


@contextlib.contextmanager
def device_process(command: list[str], *, what: str) -> Iterator[str]:
    """Run ``command``, a firmware that prints its pty path as the first stdout line (the
    emulator, or the native C firmware ``firmware/build/gaitlab-fw-host``); yield the path.
    The process gets SIGINT on exit (and SIGKILL if it does not end within 5 s).

    Raises:
        BackendError: ``what`` did not start (it printed no path).
    """
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        device = proc.stdout.readline().strip() if proc.stdout else ""
        if not device:
            raise BackendError(f"{what} did not start")
        yield device
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(1.0)


def _main(argv: list[str]) -> int:
    from gaitlab.robot.catalog import load_robot

    robot, options = argv[0], json.loads(argv[1]) if len(argv) > 1 else {}
    run_until_signalled(FirmwareEmulator(load_robot(robot), **options))
    return 0


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
