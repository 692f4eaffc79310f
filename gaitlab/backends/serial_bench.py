"""Serial link benchmark: the SerialBackend at 300 Hz against the emulated firmware on a pty.

The emulator runs in its own process (``python -c`` calling
:func:`~gaitlab.backends.emulator.main_emulate`): a microcontroller is another CPU, and in this
process it would compete for the GIL with the backend's I/O thread and distort the round trips.
The host side is a 300 Hz loop sleeping to monotonic deadlines, stepping a sine around the
measured pose while armed. Benchmarks print numbers; no test asserts on them.
"""

from __future__ import annotations

import contextlib
import signal
import statistics
import subprocess
import sys
import time
from collections.abc import Iterator

import numpy as np

from gaitlab.backends.base import BackendError
from gaitlab.backends.serial_backend import SerialBackend
from gaitlab.robot.catalog import load_robot

__all__ = ["bench_serial", "emulator_process"]

ONE_MBAUD_BYTES_PER_S = 1_000_000 / 10
"""Capacity of a 1 Mbaud 8N1 link, each direction [bytes/s]."""


_EMULATOR_CODE = """
import argparse, sys
from gaitlab.backends.emulator import main_emulate
args = argparse.Namespace(robot=sys.argv[1], baud=float(sys.argv[2]) or None,
                          telemetry_rate=100.0, drop=0.0, corrupt=0.0, physics=False, seed=None)
sys.exit(main_emulate(args))
"""


@contextlib.contextmanager
def emulator_process(robot: str, *, baud: float | None = None) -> Iterator[str]:
    """Run the firmware emulator for ``robot`` in its own process; yield its pty path.

    ``baud``: impose that link's wire time (None: as fast as the pty goes). The process gets
    SIGINT on exit (and SIGKILL if it does not end within 5 s).

    Raises:
        BackendError: the emulator did not start.
    """
    proc = subprocess.Popen(
        [sys.executable, "-c", _EMULATOR_CODE, robot, str(baud or 0)],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:
        device = proc.stdout.readline().strip() if proc.stdout else ""
        if not device:
            raise BackendError("the emulator process did not start")
        yield device
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(1.0)


def _run(robot: str, seconds: float, *, baud: float | None) -> dict[str, float]:
    with emulator_process(robot, baud=baud) as device:
        model = load_robot(robot)
        rate = 300.0
        with SerialBackend(model, device, keep_sent_targets=int(rate * seconds * 2)) as backend:
            q0 = backend.reset(np.zeros((4, 3)), base_height=0.2).q
            backend.arm()
            period = 1.0 / rate
            amplitude = np.array([0.0, 0.2, -0.3])
            clock = time.monotonic
            before = backend.stats
            sent_before = len(backend.sent_targets)
            rtt_before = int(before["rtt_samples"])
            start = clock()
            deadline = start
            ticks = 0
            late = []
            while True:
                now = clock()
                if now - start >= seconds:
                    break
                late.append(max(0.0, now - deadline))
                phase = 2 * np.pi * 1.5 * (now - start)
                backend.step(q0 + amplitude * np.sin(phase))
                ticks += 1
                deadline += period
                delay = deadline - clock()
                if delay > 0:
                    time.sleep(delay)
            elapsed = clock() - start
            time.sleep(0.05)  # let the last frames and replies arrive
            after = backend.stats
            rtt = backend.rtt_samples_ms[-(int(after["rtt_samples"]) - rtt_before) :]
            sent = len(backend.sent_targets) - sent_before
            tx = (after["tx_bytes"] - before["tx_bytes"]) / elapsed
            rx = (after["rx_bytes"] - before["rx_bytes"]) / elapsed
            result = {
                "serial_rate_hz": round(sent / elapsed, 1),
                "serial_loop_rate_hz": round(ticks / elapsed, 1),
                "serial_loop_late_ms_p99": round(1000 * float(np.percentile(late, 99)), 3),
                "serial_rtt_ms_p50": round(float(np.percentile(rtt, 50)), 3),
                "serial_rtt_ms_p99": round(float(np.percentile(rtt, 99)), 3),
                "serial_rtt_samples": len(rtt),
                "serial_tx_bytes_per_s": round(tx, 1),
                "serial_rx_bytes_per_s": round(rx, 1),
                "serial_bytes_per_s": round(tx + rx, 1),
                "serial_wire_load_pct_1mbaud": round(100 * max(tx, rx) / ONE_MBAUD_BYTES_PER_S, 2),
                "serial_telemetry_rate_hz": round(
                    (after["telemetry_received"] - before["telemetry_received"]) / elapsed, 1
                ),
                "serial_crc_errors": int(after["crc_errors"]),
                "serial_rx_dropped": int(after["rx_dropped"]),
                "serial_seconds": round(elapsed, 3),
                "serial_median_step_jitter_ms": round(1000 * statistics.median(late), 3),
            }
    return result


def bench_serial(quick: bool = False, *, robot: str = "a1") -> dict[str, float]:
    """Run the SerialBackend at 300 Hz against the emulator (in its own process) on a pty.

    ``quick``: 1 s (else 5 s), pty only; the full run adds a second run with the emulator
    imposing the wire time of 1 Mbaud (keys suffixed ``_1mbaud_wire``).

    Returns:
        ``serial_rate_hz`` (targets sent per second), ``serial_rtt_ms_p50`` / ``_p99``
        (heartbeat round trips), ``serial_tx_bytes_per_s``, ``serial_rx_bytes_per_s``,
        ``serial_bytes_per_s`` (both), ``serial_wire_load_pct_1mbaud`` (the busier direction
        against a 1 Mbaud link), and more.
    """
    seconds = 1.0 if quick else 5.0
    result = _run(robot, seconds, baud=None)
    if not quick:
        wired = _run(robot, seconds, baud=1_000_000)
        for key in ("serial_rate_hz", "serial_rtt_ms_p50", "serial_rtt_ms_p99"):
            result[f"{key}_1mbaud_wire"] = wired[key]
    return result


if __name__ == "__main__":
    import json

    print(json.dumps(bench_serial(quick="--quick" in sys.argv[1:]), indent=2))
