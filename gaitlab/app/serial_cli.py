"""``gaitlab emulate`` and ``gaitlab ports``: the serial hardware commands.

:func:`add_serial_commands` adds both sub-commands to the main parser; each parser's
``handler`` default (also in :data:`SERIAL_COMMANDS`) runs it and returns the exit code.
``python -m gaitlab.app.serial_cli emulate|ports`` runs them on their own.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable, Sequence

__all__ = ["SERIAL_COMMANDS", "add_serial_commands", "main", "run_emulate", "run_ports"]

EXIT_USAGE = 2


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
    """Add ``emulate`` and ``ports`` to a parser's sub-commands."""
    emulate = subparsers.add_parser(
        "emulate",
        help="run an emulated robot firmware on a pseudo-terminal (for testing without hardware)",
        description="Create a pty, print its device path as the first line of stdout, and run "
        "an emulated microcontroller speaking gaitlab's serial protocol on it until Ctrl-C. "
        "Connect a serial backend to the printed path.",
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
    emulate.set_defaults(handler=run_emulate)

    ports = subparsers.add_parser("ports", help="list the serial ports of this machine")
    ports.set_defaults(handler=run_ports)


def run_emulate(args: argparse.Namespace) -> int:
    """Run the emulator until Ctrl-C (exit code 0)."""
    from gaitlab.backends.emulator import main_emulate

    return main_emulate(args)


def run_ports(args: argparse.Namespace) -> int:
    """Print one line per serial port: device, then description."""
    from gaitlab.backends.serial_backend import list_ports

    ports = list_ports()
    if not ports:
        print("no serial ports found")
        return 0
    width = max(len(device) for device, _ in ports)
    for device, description in ports:
        print(f"{device:{width}s}  {description}")
    return 0


SERIAL_COMMANDS: dict[str, Callable[[argparse.Namespace], int]] = {
    "emulate": run_emulate,
    "ports": run_ports,
}
"""Sub-command name -> handler."""


def main(argv: Sequence[str] | None = None) -> int:
    """Stand-alone entry: ``python -m gaitlab.app.serial_cli emulate|ports``."""
    parser = argparse.ArgumentParser(prog="gaitlab", description="gaitlab serial commands")
    add_serial_commands(parser.add_subparsers(dest="command", metavar="COMMAND", required=True))
    args = parser.parse_args(argv)
    from gaitlab.app.cli import run_command  # the shared error handling (cli imports us)

    return run_command(args.handler, args)


if __name__ == "__main__":
    sys.exit(main())
