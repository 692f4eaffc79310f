"""``gaitlab emulate``, ``gaitlab ports`` and ``gaitlab check-device``: the serial commands.

:func:`add_serial_commands` adds the sub-commands to the main parser; each parser's
``handler`` default (also in :data:`SERIAL_COMMANDS`) runs it and returns the exit code.
``python -m gaitlab.app.serial_cli emulate|ports|check-device`` runs them on their own.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable, Sequence

__all__ = [
    "SERIAL_COMMANDS",
    "add_serial_commands",
    "main",
    "run_check_device",
    "run_emulate",
    "run_ports",
]

EXIT_USAGE = 2

DEFECTS = ("watchdog", "estop", "crc", "seq", "stall")
"""``--defect`` choices (gaitlab.serial.firmware.Defect values; no import at parser build)."""

CHECK_DEVICE_HELP = """\
What the suite sends. After the handshake it reads the measured pose q0 and configures limits
q0 +- 0.1 rad on every joint, joint 0's lower limit exactly at q0, a speed limit of 5 rad/s and
the rest pose q0 (parking goes nowhere). Without --allow-motion every TARGETS frame holds q0
exactly, except: joint 0 set 0.3 rad below its lower limit (clamped back to q0; the
TARGET_CLAMPED event proves the frame was applied, nothing moves), and in the speed rule joint 0
one count (0.2 mrad) above q0 against a 1 mrad/s speed limit. With --allow-motion the targets
rule also moves each joint in turn by 0.05 rad and back at 0.25 rad/s, one joint at a time.
The device is left disarmed. Exit status 0 only if every rule passes.
"""


def _fraction(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1], got {text!r}") from None
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"expected a fraction in [0, 1], got {value}")
    return value


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {value}")
    return value


def add_serial_commands(subparsers: argparse._SubParsersAction) -> None:
    """Add ``emulate``, ``ports`` and ``check-device`` to a parser's sub-commands."""
    emulate = subparsers.add_parser(
        "emulate",
        help="run an emulated robot firmware on a pseudo-terminal (for testing without hardware)",
        description="Create a pty, print its device path as the first line of stdout, and run "
        "an emulated microcontroller speaking gaitlab's serial protocol on it until Ctrl-C. "
        "Connect a serial backend (or check-device) to the printed path.",
    )
    emulate.add_argument(
        "--robot", default="a1", metavar="NAME|PATH", help="robot (default a1) or a URDF file"
    )
    emulate.add_argument(
        "--baud",
        type=_positive,
        default=None,
        help="emulate the wire time of this baud rate (default: none, pty speed)",
    )
    emulate.add_argument(
        "--telemetry-rate",
        type=_positive,
        default=100.0,
        metavar="HZ",
        help="telemetry rate until the host configures one (default 100)",
    )
    emulate.add_argument(
        "--drop", type=_fraction, default=0.0, help="fraction of bytes dropped, both ways"
    )
    emulate.add_argument(
        "--corrupt", type=_fraction, default=0.0, help="fraction of bytes corrupted, both ways"
    )
    emulate.add_argument(
        "--physics", action="store_true", help="simulate the robot's body with PyBullet"
    )
    emulate.add_argument("--seed", type=int, default=None, help="seed of the fault injection")
    emulate.add_argument(
        "--defect",
        action="append",
        choices=DEFECTS,
        default=[],
        help="break one rule on purpose (repeatable): watchdog never fires; estop not latched "
        "across HELLO; crc: bad-CRC frames accepted; seq: duplicate/late TARGETS applied; "
        "stall: the backlog is applied after a stall",
    )
    emulate.add_argument(
        "--stall",
        type=_positive,
        default=0.0,
        metavar="SECONDS",
        help="freeze the firmware loop once for this long, 1 s after the first TARGETS that "
        "follows an ARM",
    )
    emulate.set_defaults(handler=run_emulate)

    ports = subparsers.add_parser("ports", help="list the serial ports of this machine")
    ports.set_defaults(handler=run_ports)

    check = subparsers.add_parser(
        "check-device",
        help="run the protocol conformance suite against a device (emulator, firmware, board)",
        description="Check a device that claims to speak gaitlab's serial protocol, rule by "
        "rule: handshake and version refusal, configuration, nothing moves before ARM, targets "
        "applied, clamping and speed limit, watchdog HOLD and LIMP timing, the e-stop latch, "
        "rejected input, sequence rules, stalls, telemetry rate and round trips.",
        epilog=CHECK_DEVICE_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    check.add_argument("--device", required=True, metavar="PATH", help="port or pty path")
    check.add_argument(
        "--baud", type=_positive, default=1_000_000, help="baud rate (default 1000000)"
    )
    check.add_argument(
        "--allow-motion",
        action="store_true",
        help="allow small (0.05 rad), slow moves, one joint at a time",
    )
    check.add_argument("--json", action="store_true", help="print the report as JSON")
    check.set_defaults(handler=run_check_device)


def run_emulate(args: argparse.Namespace) -> int:
    """Run the emulator until Ctrl-C (exit code 0)."""
    from gaitlab.robot.catalog import load_robot
    from gaitlab.serial import PROTOCOL_VERSION
    from gaitlab.serial.emulator import FirmwareEmulator
    from gaitlab.serial.firmware import Defect
    from gaitlab.serial.process import run_until_signalled

    model = load_robot(args.robot)
    emulator = FirmwareEmulator(
        model,
        baud=args.baud,
        telemetry_rate=args.telemetry_rate,
        drop=args.drop,
        corrupt=args.corrupt,
        physics=args.physics,
        seed=args.seed,
        defects=[Defect(d) for d in args.defect],
        stall_once=args.stall,
    )
    wire = f"{args.baud:g} baud wire time" if args.baud else "pty speed"
    broken = f", DEFECTS: {', '.join(args.defect)}" if args.defect else ""
    stall = f", stall {args.stall:g} s" if args.stall else ""
    s = run_until_signalled(
        emulator,
        banner=f"gaitlab: emulating {model.name} firmware (protocol {PROTOCOL_VERSION}, {wire}"
        f"{broken}{stall})",
    )
    print(
        f"gaitlab: emulator stopped: {s['rx_frames_ok']} frames in, {s['frames_sent']} out, "
        f"{s['targets_applied']} targets applied, {s['rx_errors']} rx errors",
        file=sys.stderr,
    )
    return 0


def run_ports(args: argparse.Namespace) -> int:
    """Print one line per serial port: device, then description."""
    from gaitlab.serial.backend import list_ports

    ports = list_ports()
    if not ports:
        print("no serial ports found")
        return 0
    width = max(len(device) for device, _ in ports)
    for device, description in ports:
        print(f"{device:{width}s}  {description}")
    return 0


def run_check_device(args: argparse.Namespace) -> int:
    """Run the conformance suite; print the table (or JSON); 0 only if every rule passes."""
    from gaitlab.serial.conformance import run_checks

    report = run_checks(args.device, baud=round(args.baud), allow_motion=args.allow_motion)
    print(report.to_json() if args.json else report.table())
    return 0 if report.passed else 1


SERIAL_COMMANDS: dict[str, Callable[[argparse.Namespace], int]] = {
    "emulate": run_emulate,
    "ports": run_ports,
    "check-device": run_check_device,
}
"""Sub-command name -> handler."""


def main(argv: Sequence[str] | None = None) -> int:
    """Stand-alone entry: ``python -m gaitlab.app.serial_cli emulate|ports|check-device``."""
    parser = argparse.ArgumentParser(prog="gaitlab", description="gaitlab serial commands")
    add_serial_commands(parser.add_subparsers(dest="command", metavar="COMMAND", required=True))
    args = parser.parse_args(argv)
    from gaitlab.app.cli import run_command  # the shared error handling (cli imports us)

    return run_command(args.handler, args)


if __name__ == "__main__":
    sys.exit(main())
