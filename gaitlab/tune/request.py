"""A tuning request checked once, for the command line and the web page alike.

:func:`make_config` turns what the user typed (objective names, ``NAME=LO:HI`` ranges, the
budget) into a :class:`~gaitlab.tune.study.TuneConfig`, or refuses it with one line naming the
option. ``gaitlab tune`` and the page's Tune tab both call it, so they accept the same requests.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

from gaitlab.tune.errors import TuneError

if TYPE_CHECKING:
    from gaitlab.robot.model import RobotModel
    from gaitlab.robot.presets import Preset
    from gaitlab.tune.study import TuneConfig

__all__ = ["MAX_SECONDS", "MAX_SEEDS", "check_budget", "make_config"]

MAX_SECONDS = 600.0
"""Longest episode [s]."""
MAX_SEEDS = 100
"""Most episodes per trial."""


def check_budget(*, trials: int, seconds: float, seeds: int, workers: int | None = None) -> None:
    """Refuse a budget no run could use.

    Raises:
        TuneError: naming the option.
    """
    from gaitlab.tune.episode import MIN_EPISODE_SECONDS

    if not (math.isfinite(seconds) and seconds > 0):
        raise TuneError(f"--seconds: must be a positive number, got {seconds}")
    if not MIN_EPISODE_SECONDS <= seconds <= MAX_SECONDS:
        raise TuneError(
            f"--seconds: must be in [{MIN_EPISODE_SECONDS:g}, {MAX_SECONDS:g}] s "
            "(the stride ramp takes 0.5 s, the metrics need 0.5 s more)"
        )
    if trials < 1:
        raise TuneError(f"--trials: must be at least 1, got {trials}")
    if not 1 <= seeds <= MAX_SEEDS:
        raise TuneError(f"--seeds: must be in [1, {MAX_SEEDS}], got {seeds}")
    if workers is not None and workers < 1:
        raise TuneError(f"--workers: must be at least 1, got {workers}")


def make_config(
    *,
    robot: str,
    model: RobotModel,
    start: Preset,
    objective: str,
    space: Sequence[str] = (),
    fixed: Sequence[str] = (),
    target_speed: float = 0.3,
    trials: int = 100,
    seconds: float = 6.0,
    seeds: int = 3,
    seed: int = 0,
    sampler: str | None = None,
) -> TuneConfig:
    """The checked request (nothing is run or written).

    Args:
        robot: built-in robot name or URDF path (the workers load it).
        model: that robot, loaded (the ranges are checked against it).
        start: the starting parameters; every untuned parameter keeps its value.
        objective: ``speed`` or ``speed,efficiency``.
        space: ``NAME=LO:HI`` entries (display units).
        fixed: parameter names not to tune (set explicitly by the user).

    Raises:
        GaitlabError: any invalid part (one line).
    """
    from gaitlab.tune.objectives import check_objectives, parse_objectives
    from gaitlab.tune.space import parse_space
    from gaitlab.tune.study import TuneConfig

    objectives = parse_objectives(objective)
    check_budget(trials=trials, seconds=seconds, seeds=seeds)
    tuned = parse_space(space, model=model, fixed=fixed)
    if "body_height" not in tuned.names:
        model.check_body_height(start.params.body_height)
    check_objectives(objectives, start.params, target_speed=target_speed)
    return TuneConfig(
        robot=robot,
        start=start,
        objectives=objectives,
        space=tuned,
        target_speed=target_speed,
        trials=trials,
        seconds=seconds,
        seeds=seeds,
        seed=seed,
        sampler=sampler,
    )
