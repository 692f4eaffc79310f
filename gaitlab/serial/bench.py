"""Serial link benchmark: the SerialBackend at 300 Hz against the emulated firmware on a pty.

The emulator runs in its own process (:func:`~gaitlab.serial.process.emulator_process`):
a microcontroller is another CPU, and in this process it would compete for the GIL with the
backend's I/O thread and distort the round trips.
The host side is a 300 Hz loop sleeping to monotonic deadlines, stepping a sine around the
measured pose while armed. Benchmarks print numbers; no test asserts on them.
"""

from __future__ import annotations

import binascii
import statistics
import sys
import time
import timeit
from collections.abc import Callable
from contextlib import AbstractContextManager

import numpy as np

from gaitlab.robot.catalog import load_robot
from gaitlab.robot.model import RobotModel
from gaitlab.serial import framing
from gaitlab.serial import messages as m
from gaitlab.serial.backend import SerialBackend
from gaitlab.serial.conformance import run_checks
from gaitlab.serial.process import emulator_process

__all__ = ["bench_framing", "bench_serial", "check_device_seconds", "drive_link"]

ONE_MBAUD_BYTES_PER_S = 1_000_000 / 10
"""Capacity of a 1 Mbaud 8N1 link, each direction [bytes/s]."""


def drive_link(
    robot: str,
    seconds: float,
    *,
    baud: float | None,
    model: RobotModel | None = None,
    open_device: Callable[[], AbstractContextManager[str]] | None = None,
) -> dict[str, float]:
    """Drive the link for ``seconds``; the device is the emulator for ``robot`` unless
    ``open_device`` yields another one (the native C firmware: ``firmware_bench``)."""
    opened = open_device() if open_device is not None else emulator_process(robot, baud=baud)
    with opened as device:
        model = model or load_robot(robot)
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
    result = drive_link(robot, seconds, baud=None)
    if not quick:
        wired = drive_link(robot, seconds, baud=1_000_000)
        for key in ("serial_rate_hz", "serial_rtt_ms_p50", "serial_rtt_ms_p99"):
            result[f"{key}_1mbaud_wire"] = wired[key]
    return result


def check_device_seconds(robot: str = "a1") -> dict[str, float]:
    """The whole ``gaitlab check-device`` suite against the emulator (in its own process).

    Returns:
        ``check_device_seconds`` (the suite's wall time) and ``check_device_passed`` (1 or 0).
    """
    with emulator_process(robot) as device:
        report = run_checks(device)
    return {
        "check_device_seconds": round(report.seconds, 2),
        "check_device_passed": int(report.passed),
    }


def _crc_bitwise(data: bytes) -> int:
    """The loop of the protocol document's C listing, in Python (what the code used before)."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def _cobs_loop(data: bytes) -> bytes:
    """A hand-written COBS encoder (the code before the ``cobs`` package), for comparison."""
    out = bytearray()
    for block in data.split(b"\x00"):
        while len(block) >= 254:
            out += b"\xff" + block[:254]
            block = block[254:]
        out.append(len(block) + 1)
        out += block
    return bytes(out)


def bench_framing(number: int = 20_000) -> dict[str, float]:
    """Framing costs [us] for one TELEMETRY frame (63-byte body): CRC and COBS by the library
    calls against hand-written loops, and a whole frame encoded and decoded."""
    msg = m.Telemetry(q=tuple(range(12)))
    body = framing.HEADER.pack(msg.TYPE, 7) + msg.pack()
    encoded = framing.cobs_encode(body + framing.CRC.pack(framing.crc16_ccitt_false(body)))
    frame = framing.encode_frame(msg, 7)
    decoder = framing.FrameDecoder()

    def us(fn) -> float:  # noqa: ANN001
        return round(min(timeit.repeat(fn, number=number, repeat=3)) / number * 1e6, 3)

    return {
        "framing_crc_us": us(lambda: binascii.crc_hqx(body, 0xFFFF)),
        "framing_crc_loop_us": us(lambda: _crc_bitwise(body)),
        "framing_cobs_encode_us": us(lambda: framing.cobs_encode(body)),
        "framing_cobs_loop_us": us(lambda: _cobs_loop(body)),
        "framing_cobs_decode_us": us(lambda: framing.cobs_decode(encoded)),
        "framing_encode_frame_us": us(lambda: framing.encode_frame(msg, 7)),
        "framing_decode_frame_us": us(lambda: decoder.feed(frame)),
    }


if __name__ == "__main__":
    import json

    figures = bench_framing()
    figures.update(check_device_seconds())
    figures.update(bench_serial(quick="--quick" in sys.argv[1:]))
    print(json.dumps(figures, indent=2))
