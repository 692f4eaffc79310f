"""Tuner throughput for ``gaitlab bench``: trials per minute with 1 and 2 workers, and overhead.

A small study tunes the trot for speed in a narrow space around Table 2 (so that nearly every
episode runs to the end and trials are alike), one episode per trial, 6 s of gait (2 s with
``quick``), through the real path: Optuna ask/tell, the SQLite study, a local process pool.
The pools are warmed up first (process start, imports, robot and PyBullet loading are not
counted). ``tune_overhead_pct`` compares the 1-worker trial loop's wall time with the wall time
of its episodes measured inside the worker (stand-up, gait, PyBullet, metrics): what the study,
Optuna, SQLite and the process pool add.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from gaitlab.robot.model import RobotModel

__all__ = ["bench_tune"]

_SPACE = ("stride_length=0.05:0.07", "omega_sw=11:14")
"""The benchmark study's space (display units), around the Table 2 trot."""
_FIXED = ("beta", "stride_height", "body_height")
"""Parameters the benchmark study keeps at the trot's values."""


def _robot_argument(model: RobotModel) -> str:
    from gaitlab.robot.catalog import BUILTIN_ROBOTS

    return model.name if model.name in BUILTIN_ROBOTS else str(model.urdf_path)


def bench_tune(model: RobotModel, quick: bool = False) -> dict[str, float | int]:
    """``tune_trials_per_min_w1``, ``tune_trials_per_min_w2``, ``tune_scaling`` (w2 / w1) and
    ``tune_overhead_pct`` (a trial's wall time against the bare episode, in %)."""
    from gaitlab.robot.presets import PresetLibrary
    from gaitlab.tune.episode import EpisodeJob, quiet_logs
    from gaitlab.tune.executors import LocalExecutor
    from gaitlab.tune.objectives import OBJECTIVES
    from gaitlab.tune.space import parse_space
    from gaitlab.tune.study import TuneConfig, run_study, study_outcome

    quiet_logs()
    seconds = 2.0 if quick else 6.0
    trials = 4 if quick else 10
    config = TuneConfig(
        robot=_robot_argument(model),
        start=PresetLibrary().load("trot"),
        objectives=(OBJECTIVES["speed"],),
        space=parse_space(_SPACE, model=model, fixed=_FIXED),
        trials=trials,
        seconds=seconds,
        seeds=1,
    )
    loops: dict[int, float] = {}
    episode_wall = 0.0
    with tempfile.TemporaryDirectory(prefix="gaitlab-bench-tune-") as tmp:
        for workers in (1, 2):
            with LocalExecutor(workers) as executor:
                warm = EpisodeJob(config.robot, config.start.params, 0.01, config.conditions[0])
                for future in [executor.submit(warm) for _ in range(workers)]:
                    future.result()
                result = run_study(config, Path(tmp) / f"w{workers}", executor, write_report=False)
            loops[workers] = result.loop_seconds
            if workers == 1:
                # The episodes' own wall time, measured in the worker around the simulation at
                # the same time as the loop (a busy machine slows both alike).
                for trial in result.study.get_trials(deepcopy=False):
                    outcome = study_outcome(trial)
                    episode_wall += sum(e["wall"] for e in outcome.episodes) if outcome else 0.0
    w1 = trials / loops[1] * 60.0
    w2 = trials / loops[2] * 60.0
    return {
        "tune_trials_per_min_w1": round(w1, 2),
        "tune_trials_per_min_w2": round(w2, 2),
        "tune_scaling": round(w2 / w1, 3),
        "tune_overhead_pct": round(100.0 * (loops[1] / episode_wall - 1.0), 1),
        "tune_episode_s": seconds,
        "tune_trials_timed": trials,
    }
