"""Benchmark of the native C reference firmware: the SerialBackend at 300 Hz against
``firmware/build/gaitlab-fw-host`` on a pty, measured exactly as :mod:`gaitlab.serial.bench`
measures the Python emulator (same 300 Hz loop, same statistics), so the two sit side by side
in ``gaitlab bench``.

The binary is built by ``make -C firmware host`` (a C compiler and make); this module never
builds it. Benchmarks print numbers; no test asserts on them.
"""

from __future__ import annotations

import logging
from pathlib import Path

from gaitlab.robot.model import RobotModel
from gaitlab.serial.bench import drive_link
from gaitlab.serial.calibration import default_calibration
from gaitlab.serial.process import device_process

__all__ = ["FIRMWARE_HOST", "bench_serial_c"]

log = logging.getLogger(__name__)

FIRMWARE_HOST = Path(__file__).resolve().parents[2] / "firmware" / "build" / "gaitlab-fw-host"
"""The native firmware binary, in a source checkout (``make -C firmware host``)."""


def bench_serial_c(model: RobotModel, quick: bool = False) -> dict[str, float]:
    """Drive the native C firmware with the SerialBackend at 300 Hz for 2 s (``quick``) or 10 s.

    The firmware boots in the model's rest pose (servo angles of its default calibration), as a
    robot lying on its belly would be.

    Returns:
        ``serial_c_rate_hz`` (targets sent per second), ``serial_c_rtt_ms_p50`` / ``_p99``
        (heartbeat round trips), ``serial_c_telemetry_rate_hz`` and the other figures of
        :func:`gaitlab.serial.bench.bench_serial` with the prefix ``serial_c_``; ``{}`` (with
        the reason logged) if the binary is not built.
    """
    if not FIRMWARE_HOST.is_file():
        log.warning(
            "serial_c benchmark skipped: %s is not built (run `make -C firmware host`)",
            FIRMWARE_HOST,
        )
        return {}
    cal = default_calibration(model)
    pose = ",".join(f"{v:.6f}" for v in cal.urdf_to_servo(cal.rest).ravel())
    command = [str(FIRMWARE_HOST), "--initial-pose", pose]
    result = drive_link(
        model.name,
        2.0 if quick else 10.0,
        baud=None,
        model=model,
        open_device=lambda: device_process(command, what="the native C firmware"),
    )
    return {key.replace("serial_", "serial_c_", 1): value for key, value in result.items()}


if __name__ == "__main__":
    import json
    import sys

    from gaitlab.robot.catalog import load_robot

    logging.basicConfig(level=logging.INFO)
    figures = bench_serial_c(load_robot("a1"), quick="--quick" in sys.argv[1:])
    print(json.dumps(figures, indent=2))
