"""The tuner's files besides the study: ``best.json`` (a preset) and ``trials.csv``.

Both are derived from the study alone (its trials and their stored outcomes), so they describe
every trial of a resumed study too, and both are written atomically (:mod:`gaitlab.atomicfile`
through the preset writer, or directly): an interrupted run leaves the previous version or the
new one, never half a file.

``trials.csv`` has one row per trial: ``number``, ``state`` (COMPLETE, FAIL), ``interrupted``
(1 for a trial cut short by Ctrl-C), ``failure`` (why it failed), ``objective_<name>`` (the mean
over the episodes) and ``worst_<name>`` (the worst episode) for each objective, the tuned
parameters in display units (as in preset files: degrees for ``direction``), the mean metrics
(:data:`~gaitlab.tune.trial.METRIC_COLUMNS`, SI units), ``wall_s`` (the episodes' wall time
summed) and the start and end times.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from gaitlab.atomicfile import atomic_write_text
from gaitlab.errors import PresetError
from gaitlab.robot.presets import Preset, check_preset_name, save_preset
from gaitlab.tune.objectives import Objective
from gaitlab.tune.trial import METRIC_COLUMNS

if TYPE_CHECKING:
    from optuna.trial import FrozenTrial

    from gaitlab.tune.study import TuneConfig

__all__ = ["BEST_FILE", "TRIALS_FILE", "best_preset", "pick_best", "write_best", "write_trials_csv"]

BEST_FILE = "best.json"
TRIALS_FILE = "trials.csv"
_MAX_NAME = 64


def _compromise(front: Sequence[FrozenTrial], objectives: Sequence[Objective]) -> FrozenTrial:
    """The Pareto trial nearest the ideal point, each objective scaled to [0, 1] over the
    front (1 = the front's best)."""

    def goodness(trial: FrozenTrial) -> float:
        total = 0.0
        for i, o in enumerate(objectives):
            values = [t.values[i] for t in front]
            lo, hi = min(values), max(values)
            if hi == lo:
                continue
            g = (trial.values[i] - lo) / (hi - lo)
            g = g if o.direction == "maximize" else 1.0 - g
            total += (1.0 - g) ** 2
        return math.sqrt(total)

    return min(front, key=lambda t: (goodness(t), t.number))


def pick_best(study: Any, objectives: Sequence[Objective]) -> FrozenTrial | None:
    """The best complete trial (lowest number on ties), or for several objectives the
    compromise on the Pareto front; None before any trial completed."""
    from optuna.trial import TrialState

    complete = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    if not complete:
        return None
    if len(objectives) == 1:
        sign = -1.0 if objectives[0].direction == "maximize" else 1.0
        return min(complete, key=lambda t: (sign * t.values[0], t.number))
    return _compromise(study.best_trials, objectives)


def _preset_name(start: str) -> str:
    name = f"{start[: _MAX_NAME - 6]}-tuned"
    try:
        return check_preset_name(name)
    except PresetError:
        return "tuned"


def best_preset(config: TuneConfig, trial: FrozenTrial) -> Preset:
    """The preset of ``trial``: the starting preset with the trial's tuned values."""
    params = config.space.apply(config.start.params, trial.params)
    values = ", ".join(
        f"{o.name} {o.format(v)}" for o, v in zip(config.objectives, trial.values, strict=True)
    )
    description = (
        f"Tuned by gaitlab tune from '{config.start.name}' on {config.robot}: trial "
        f"{trial.number}, {values} (mean of {config.seeds} episodes of {config.seconds:g} s)."
    )
    return Preset(_preset_name(config.start.name), params, description, source=BEST_FILE)


def write_best(out: Path, config: TuneConfig, trial: FrozenTrial) -> Path:
    """Write ``trial``'s preset to ``out/best.json`` (replacing it)."""
    return save_preset(out / BEST_FILE, best_preset(config, trial), overwrite=True)


def _cell(value: Any) -> Any:
    if value is None:
        return ""
    if isinstance(value, bool):
        return int(value)
    return value


def write_trials_csv(out: Path, config: TuneConfig, study: Any) -> Path:
    """Write every trial of ``study`` to ``out/trials.csv`` (see the module docstring)."""
    from gaitlab.tune.study import INTERRUPTED_ATTR, study_outcome

    names = [o.name for o in config.objectives]
    dims = config.space.dimensions
    header = [
        "number",
        "state",
        "interrupted",
        "failure",
        *(f"objective_{n}" for n in names),
        *(f"worst_{n}" for n in names),
        *(d.name for d in dims),
        *METRIC_COLUMNS,
        "wall_s",
        "datetime_start",
        "datetime_complete",
    ]
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(header)
    for trial in study.get_trials(deepcopy=False):
        outcome = study_outcome(trial)
        interrupted = bool(trial.user_attrs.get(INTERRUPTED_ATTR, False))
        values = list(trial.values) if trial.values is not None else [None] * len(names)
        worst = list(outcome.worst) if outcome and outcome.worst else [None] * len(names)
        metrics = outcome.metrics if outcome else {}
        wall = sum(e.get("wall", 0.0) for e in outcome.episodes) if outcome else None
        params = [
            d.spec.to_display(trial.params[d.name]) if d.name in trial.params else None
            for d in dims
        ]
        row = [
            trial.number,
            trial.state.name,
            interrupted,
            outcome.failure if outcome else ("interrupted" if interrupted else None),
            *values,
            *worst,
            *params,
            *(metrics.get(m) for m in METRIC_COLUMNS),
            wall,
            trial.datetime_start.isoformat(timespec="seconds") if trial.datetime_start else None,
            trial.datetime_complete.isoformat(timespec="seconds")
            if trial.datetime_complete
            else None,
        ]
        writer.writerow([_cell(v) for v in row])
    path = out / TRIALS_FILE
    atomic_write_text(path, buffer.getvalue())
    return path
