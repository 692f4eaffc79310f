"""The ``gaitlab`` command line.

Every expected failure (unknown preset or parameter, value out of range, unusable URDF, bad
file) exits with status 2 and one line ``gaitlab: error: ...``, never a traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from gaitlab import __version__
from gaitlab.app.serial_cli import SERIAL_COMMANDS, add_serial_commands
from gaitlab.app.serve import add_serve_arguments
from gaitlab.core.params import PARAM_SPECS, GaitParams, apply_assignments
from gaitlab.errors import GaitlabError
from gaitlab.tune.cli import add_tune_command, cmd_tune

__all__ = ["build_parser", "main", "run_command"]

EXIT_USAGE = 2


def _parameter_table() -> str:
    lines = ["parameters (NAME=VALUE, display units):"]
    for s in PARAM_SPECS:
        if s.kind == "float":
            rng = f"[{s.display_low:g}, {s.display_high:g}] {s.shown_unit}".rstrip()
            default = f"{s.to_display(s.default):.6g}"
        elif s.kind == "offsets":
            rng, default = "4 values, deg", "-"
        else:
            rng, default = "|".join(str(c) for c in s.choices), str(s.default)
        lines.append(f"  {s.name:15s} {rng:28s} default {default}")
    return "\n".join(lines)


def _add_robot_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--robot",
        default="a1",
        metavar="NAME|PATH",
        help="built-in robot (a1, aliengo, mini_cheetah; default a1) or a URDF file",
    )
    p.add_argument(
        "--preset",
        default="trot",
        metavar="NAME|PATH",
        help="preset name (walk, trot, pace, gallop, or your own) or a preset .json file "
        "(default trot)",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="override one parameter on top of the preset (repeatable); see the table below",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="gaitlab",
        description="Interactive CPG gait tuning for quadruped robots (Danilov & Diane 2022). "
        "Without a command: `gaitlab serve` (PyBullet, A1, trot, http://127.0.0.1:8080).",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"gaitlab {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    serve = sub.add_parser(
        "serve",
        help="serve the web tuning app (the default command)",
        description="Serve the web app: the robot and its foot trajectories in the browser, every "
        "parameter a slider, presets, teleop. Without arguments: PyBullet, A1, trot, "
        "http://127.0.0.1:8080.",
    )
    add_serve_arguments(serve)

    trace = sub.add_parser(
        "trace",
        help="run the gait generator without physics and write a CSV table",
        description="Run CPG + mapping + IK without physics; write one CSV row per tick: t, "
        "phase_RF..phase_LH (rad), foot_RF_x..foot_LH_z (m, body frame), q_RF_0..q_LH_2 "
        "(rad, URDF convention), ok_RF..ok_LH.",
        epilog=_parameter_table(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    _add_robot_args(trace)
    trace.add_argument("--seconds", type=float, default=5.0, help="duration in s (default 5)")
    trace.add_argument("--rate", type=float, default=300.0, help="control rate in Hz (default 300)")
    trace.add_argument("--out", type=Path, required=True, metavar="FILE.csv", help="output file")

    bench = sub.add_parser(
        "bench",
        help="print speed figures as JSON",
        description="Time the generator (CPG + mapping + IK) for one robot and a batch of 4096, "
        "the simulation loop against bare PyBullet stepping, the serial link against the "
        "firmware emulator on a pty, and the web app with one headless browser; print one "
        "JSON object.",
    )
    bench.add_argument("--robot", default="a1", metavar="NAME|PATH", help="robot (default a1)")
    bench.add_argument(
        "--quick", action="store_true", help="fewer repetitions, no cold JIT compile (smoke test)"
    )
    bench.add_argument(
        "--only",
        action="append",
        choices=["generator", "sim", "ui", "serial", "tune"],
        help="run only these sections (repeatable; default all)",
    )

    experiment = sub.add_parser(
        "experiment",
        help="run the paper's simulation experiments (PyBullet), write metrics and plots",
        description="Run one of the paper's section 3.1 experiments in PyBullet at 300 Hz and "
        "write metrics.json and PNG plots (and, for 'all', report.md) into --out.",
    )
    experiment.add_argument(
        "name",
        choices=[
            "gaits",
            "frequency",
            "stride",
            "transition",
            "turning",
            "sidewalk",
            "heading",
            "all",
        ],
        help="gaits: 5 s per gait; frequency: omega_sw 4pi->6pi; stride: S_L 0.03->0.08 m; "
        "transition: walk->trot; turning: four turns in 15 s; sidewalk: 90 and 45 deg; "
        "heading: 20 s straight walk, trot and fast trot, heading drift; all",
    )
    experiment.add_argument("--out", type=Path, required=True, metavar="DIR", help="output dir")
    experiment.add_argument("--robot", default="a1", metavar="NAME|PATH", help="robot (default a1)")
    experiment.add_argument(
        "--friction", type=float, default=None, help="ground friction coefficient (default 0.8)"
    )
    experiment.add_argument(
        "--seed",
        type=int,
        default=None,
        help="start the oscillators from random states with this seed (default: on the pattern)",
    )
    experiment.add_argument(
        "--balance",
        choices=["on", "off"],
        default="off",
        help="on: run with the posture and heading feedback (not in the paper) at the gains "
        "tuned for the A1, recorded in metrics.json; off (default): the paper's open loop",
    )

    soak = sub.add_parser(
        "soak",
        help="run the hardware path for minutes (emulator, armed trot, reloading browser)",
        description="Soak test: the firmware emulator in its own process, the serial backend, "
        "the control loop and the web app, armed and trotting, with a headless browser that "
        "reloads the page every --reload-every seconds. Prints JSON: soak_link_losses, "
        "soak_disarms, rss_growth_mb, thread_growth, control_overrun_pct, serial_rtt_ms_p99.",
    )
    soak.add_argument("--robot", default="a1", metavar="NAME|PATH", help="robot (default a1)")
    soak.add_argument("--minutes", type=float, default=10.0, help="duration (default 10)")
    soak.add_argument(
        "--reload-every", type=float, default=30.0, metavar="S", help="page reload period (30 s)"
    )

    add_serial_commands(sub)
    add_tune_command(sub)

    presets = sub.add_parser("presets", help="list the available presets")
    presets.add_argument("--show", metavar="NAME", help="print one preset's file")
    return parser


def _resolve_params(preset: str, overrides: Sequence[str]) -> GaitParams:
    from gaitlab.robot.presets import PresetLibrary

    return apply_assignments(PresetLibrary().resolve(preset).params, overrides)


def _cmd_trace(args: argparse.Namespace) -> int:
    from gaitlab.app.trace import stream_trace_csv
    from gaitlab.robot.catalog import load_robot

    if not args.seconds > 0 or not args.rate > 0:
        raise GaitlabError("--seconds and --rate must be positive")
    if args.seconds * args.rate > 10_000_000:
        raise GaitlabError("--seconds x --rate is over 10 million ticks; trace a shorter span")
    params = _resolve_params(args.preset, args.overrides)
    model = load_robot(args.robot)
    model.check_body_height(params.body_height)
    # Streams the rows to a temporary file beside --out (constant memory); --out appears only
    # when the trace is complete. A bad --out fails before the first tick.
    result = stream_trace_csv(args.out, model, params, seconds=args.seconds, rate=args.rate)
    print(f"wrote {result.ticks} ticks of {params.gait} on {model.name} to {args.out}")
    if result.failed_ticks:
        print(
            f"warning: {result.failed_ticks} ticks had unreachable foot targets or joint-limit "
            f"violations (ok_* columns are 0 there); first: {'; '.join(result.failures)}",
            file=sys.stderr,
        )
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from gaitlab.app.bench import run_bench
    from gaitlab.robot.catalog import load_robot

    sections = tuple(args.only) if args.only else ("generator", "sim", "serial", "tune", "ui")
    # stdout carries the JSON object alone (``gaitlab bench | jq``): what the sections print
    # (viser's "Server stopped", for one) goes to stderr.
    with contextlib.redirect_stdout(sys.stderr):
        figures = run_bench(load_robot(args.robot), quick=args.quick, sections=sections)
    print(json.dumps(figures))
    return 0


def _cmd_experiment(args: argparse.Namespace) -> int:
    from gaitlab.app.experiments import run_experiment
    from gaitlab.app.report import summarize
    from gaitlab.backends.pybullet_backend import DEFAULT_GROUND_FRICTION, PyBulletBackend
    from gaitlab.robot.catalog import load_robot

    friction = DEFAULT_GROUND_FRICTION if args.friction is None else args.friction
    if not friction > 0:
        raise GaitlabError("--friction must be positive")
    model = load_robot(args.robot)

    def backend(m):
        return PyBulletBackend(m, ground_friction=friction)

    info = {"name": "pybullet", "ground_friction": friction, "dt": 1.0 / 300.0}
    doc = run_experiment(
        args.name,
        model,
        args.out,
        backend_factory=backend,
        backend_info=info,
        seed=args.seed,
        balance=args.balance == "on",
    )
    print(summarize(args.name, doc))
    print(f"wrote {args.out / 'metrics.json'}")
    return 0


def _cmd_presets(args: argparse.Namespace) -> int:
    from gaitlab.robot.presets import PresetLibrary, preset_to_json

    lib = PresetLibrary()
    if args.show:
        print(preset_to_json(lib.resolve(args.show)), end="")
        return 0
    for entry in lib.entries():  # a bad file is listed with its reason; the status stays 0
        desc = entry.description if entry.error is None else f"(invalid: {entry.error})"
        print(f"{entry.name:16s} {entry.kind:8s} {desc}")
    print(f"user presets: {lib.user_dir}")
    return 0


def _cmd_soak(args: argparse.Namespace) -> int:
    from gaitlab.app.soak import run_soak

    figures = run_soak(robot=args.robot, minutes=args.minutes, reload_every=args.reload_every)
    print(json.dumps(figures))
    return 0


def _cmd_serve(args: argparse.Namespace) -> int:
    from gaitlab.app.serve import run_serve

    return run_serve(args)


_COMMANDS = {
    "serve": _cmd_serve,
    "trace": _cmd_trace,
    "bench": _cmd_bench,
    "experiment": _cmd_experiment,
    "presets": _cmd_presets,
    "soak": _cmd_soak,
    "tune": cmd_tune,
    **SERIAL_COMMANDS,
}


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0].startswith("--") and argv[0] not in ("--help", "--version"):
        argv.insert(0, "serve")  # plain `gaitlab` (or `gaitlab --port 9000`) serves the app
    args = parser.parse_args(argv)
    return run_command(_COMMANDS[args.command], args)


def run_command(handler: Callable[[argparse.Namespace], int], args: argparse.Namespace) -> int:
    """Run a command handler: an expected failure is one line on stderr and exit status 2."""
    try:
        return handler(args)
    except GaitlabError as exc:
        print(f"gaitlab: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
