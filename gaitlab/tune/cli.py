"""``gaitlab tune``: the command line of the tuner.

Every argument is checked before anything is written: a bad request (unknown parameter or
objective, a range outside the parameter's, LO >= HI, ``--ray`` without Ray, a study in
``--out`` made with other options, an objective the backend cannot measure) is one line
``gaitlab: error: ...``, exit status 2, and ``--out`` is not even created.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from gaitlab.core.params import apply_assignments
from gaitlab.tune.objectives import OBJECTIVES
from gaitlab.tune.space import DEFAULT_SPACE

if TYPE_CHECKING:
    from gaitlab.robot.presets import Preset

__all__ = ["EXIT_INTERRUPTED", "add_tune_command", "cmd_tune", "config_from_args"]

EXIT_INTERRUPTED = 130
"""Exit status after Ctrl-C (the study and best.json are consistent)."""


def _epilog() -> str:
    lines = ["objectives:"]
    lines += [f"  {o.name:11s} {o.direction}: {o.summary}" for o in OBJECTIVES.values()]
    lines += [
        "",
        f"default space: {', '.join(DEFAULT_SPACE)} over their whole range (body_height: the "
        "heights the robot can stand at); --space NAME=LO:HI (display units, as --set) narrows "
        "one or adds another continuous parameter; --set NAME=VALUE fixes one.",
        "",
        "outputs in --out: study.db (Optuna; the same command resumes it), best.json (a preset), "
        "trials.csv, report.md and PNGs.",
    ]
    return "\n".join(lines)


def add_tune_command(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``tune`` subcommand to ``gaitlab``'s subparsers; returns its parser."""
    p = subparsers.add_parser(
        "tune",
        help="search gait parameters that maximise speed, tracking, efficiency or stability",
        description="Tune gait parameters in PyBullet with Optuna (TPE, CMA-ES; NSGA-II for "
        "several objectives): each trial runs --seeds episodes (random oscillator starts, "
        "ground friction +-20 percent) on --workers local processes or a Ray cluster.",
        epilog=_epilog(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--objective",
        required=True,
        metavar="NAME[,NAME]",
        help=f"{'|'.join(OBJECTIVES)}; several (comma-separated) give a Pareto front",
    )
    p.add_argument("--preset", default="trot", metavar="NAME|PATH", help="start (default trot)")
    p.add_argument("--robot", default="a1", metavar="NAME|PATH", help="robot (default a1)")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="fix one parameter on top of the preset (repeatable; not tuned)",
    )
    p.add_argument(
        "--space",
        action="append",
        default=[],
        metavar="NAME=LO:HI",
        help="range of one tuned parameter, display units (repeatable)",
    )
    p.add_argument(
        "--target-speed", type=float, default=0.3, metavar="M_S", help="v* in m/s (default 0.3)"
    )
    p.add_argument("--trials", type=int, default=100, help="trials in the study (default 100)")
    p.add_argument(
        "--seconds", type=float, default=6.0, help="gait time per episode in s (default 6)"
    )
    p.add_argument("--seeds", type=int, default=3, help="episodes per trial (default 3)")
    p.add_argument("--seed", type=int, default=0, help="seed of episodes and sampler (default 0)")
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help=f"episodes at once (default: the number of cores, {os.cpu_count()}; with --ray "
        "the cluster's CPUs)",
    )
    p.add_argument(
        "--ray",
        default=None,
        metavar="ADDRESS|auto",
        help='run the episodes on a Ray cluster (pip install "gaitlab[cluster]")',
    )
    p.add_argument(
        "--sampler",
        choices=["tpe", "cmaes", "nsga2"],
        default=None,
        help="Optuna sampler (default: tpe for one objective, nsga2 for several)",
    )
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    return p


def _start_preset(name_or_path: str, overrides: Sequence[str]) -> Preset:
    from gaitlab.robot.presets import Preset, PresetLibrary

    preset = PresetLibrary().resolve(name_or_path)
    params = apply_assignments(preset.params, overrides)
    return Preset(preset.name, params, preset.description, preset.source)


def config_from_args(args: argparse.Namespace) -> Any:
    """The :class:`~gaitlab.tune.study.TuneConfig` of parsed arguments (nothing is written).

    Raises:
        GaitlabError: any invalid argument (one line).
    """
    from gaitlab.robot.catalog import load_robot
    from gaitlab.tune.objectives import parse_objectives
    from gaitlab.tune.request import check_budget, make_config

    parse_objectives(args.objective)  # the objective's error first, before any loading
    check_budget(trials=args.trials, seconds=args.seconds, seeds=args.seeds, workers=args.workers)
    return make_config(
        robot=args.robot,
        model=load_robot(args.robot),
        start=_start_preset(args.preset, args.overrides),
        objective=args.objective,
        space=args.space,
        fixed=[text.partition("=")[0].strip() for text in args.overrides],
        target_speed=args.target_speed,
        trials=args.trials,
        seconds=args.seconds,
        seeds=args.seeds,
        seed=args.seed,
        sampler=args.sampler,
    )


def cmd_tune(args: argparse.Namespace) -> int:
    """Run ``gaitlab tune``."""
    from gaitlab.tune.progress import Progress, format_duration
    from gaitlab.tune.study import check_resumable, run_study

    config = config_from_args(args)
    if args.ray is not None:
        from gaitlab.tune.ray_backend import check_ray

        check_ray()
    resuming = check_resumable(args.out, config)

    if args.ray is not None:
        from gaitlab.tune.ray_backend import RayExecutor

        executor: Any = RayExecutor(args.ray, workers=args.workers)
    else:
        from gaitlab.tune.executors import LocalExecutor

        executor = LocalExecutor(args.workers)
    progress = Progress(config.objectives)
    what = "resuming" if resuming else "starting"
    print(
        f"tune: {what} {args.out / 'study.db'}: {', '.join(o.name for o in config.objectives)} "
        f"of {config.start.name} on {config.robot}, {config.trials} trials x {config.seeds} "
        f"episodes of {config.seconds:g} s, on {executor.name}",
        file=sys.stderr,
    )
    try:
        result = run_study(config, args.out, executor, progress=progress)
    finally:
        progress.close()
        executor.close()
    _print_summary(args.out, config, result, format_duration)
    return EXIT_INTERRUPTED if result.interrupted else 0


def _print_summary(out: Path, config: Any, result: Any, fmt: Any) -> None:
    from optuna.trial import TrialState

    trials = result.study.get_trials(deepcopy=False)
    complete = sum(t.state == TrialState.COMPLETE for t in trials)
    print(
        f"{len(trials)} trials in the study ({complete} complete, {len(trials) - complete} "
        f"failed); this run: {result.new_trials} in {fmt(result.loop_seconds)}"
        + (" (interrupted: the same command resumes)" if result.interrupted else "")
    )
    if result.best is None:
        print("no trial completed: no best.json")
    else:
        parts = []
        for i, o in enumerate(config.objectives):
            start = (
                o.format(result.baseline.values[i])
                if result.baseline.values is not None
                else "failed"
            )
            parts.append(f"{o.name} {o.format(result.best.values[i])} (start preset: {start})")
        print(f"best trial {result.best.number}: " + ", ".join(parts))
    print(f"wrote {out / 'best.json'}, {out / 'trials.csv'}, {out / 'report.md'}")
