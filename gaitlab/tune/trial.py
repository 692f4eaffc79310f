"""A trial's score from its episodes: the mean objective, the worst episode, the mean metrics.

A trial runs every episode condition of the study (``--seeds`` of them). It fails when any
episode fails (a fall, an unreachable foot target, invalid parameters, a metric not measured):
a gait that falls once in three tries is not a good gait. A failed trial keeps its reason and
the metrics its episodes measured, so it is recorded, never fatal.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from gaitlab.core.legs import LEG_NAMES
from gaitlab.core.params import GaitParams
from gaitlab.tune.episode import EpisodeCondition, EpisodeResult
from gaitlab.tune.objectives import Objective, ObjectiveUnavailable, along_command

__all__ = ["METRIC_COLUMNS", "TrialOutcome", "flatten_metrics", "score_trial"]

METRIC_COLUMNS: tuple[str, ...] = (
    "speed_along",
    "speed_x",
    "speed_y",
    "commanded_speed_x",
    "commanded_speed_y",
    "speed_error",
    "speed_ratio",
    "yaw_rate",
    "yaw_rate_error",
    "roll_rms",
    "pitch_rms",
    "height_rms",
    "foot_slip",
    "cost_of_transport",
    *(f"duty_factor_{leg}" for leg in LEG_NAMES),
    "phase_error",
)
"""Flat names of the metrics (vectors split by component; ``speed_along`` is the speed along
the commanded direction), as in ``trials.csv``. Each is the mean over the trial's episodes."""


@dataclass(frozen=True)
class TrialOutcome:
    """A trial's result, JSON-ready (stored in the study as user attributes)."""

    values: tuple[float, ...] | None
    """Mean objective value per objective, or None for a failed trial."""
    worst: tuple[float, ...] | None
    """Worst episode's value per objective, or None."""
    metrics: dict[str, float | None]
    """Mean of each :data:`METRIC_COLUMNS` over the episodes that measured it (None: none)."""
    failure: str | None
    """Why the trial failed, or None."""
    episodes: list[dict[str, Any]] = field(default_factory=list)
    """Per episode: oscillator seed, friction, values, failure, survived [s], wall [s]."""

    @property
    def failed(self) -> bool:
        return self.values is None

    def as_json(self) -> dict[str, Any]:
        return {
            "values": None if self.values is None else list(self.values),
            "worst": None if self.worst is None else list(self.worst),
            "metrics": self.metrics,
            "failure": self.failure,
            "episodes": self.episodes,
        }

    @classmethod
    def from_json(cls, doc: dict[str, Any]) -> TrialOutcome:
        values, worst = doc.get("values"), doc.get("worst")
        return cls(
            values=None if values is None else tuple(values),
            worst=None if worst is None else tuple(worst),
            metrics=dict(doc.get("metrics") or {}),
            failure=doc.get("failure"),
            episodes=list(doc.get("episodes") or []),
        )


def flatten_metrics(result: EpisodeResult, params: GaitParams) -> dict[str, float | None]:
    """One episode's metrics under :data:`METRIC_COLUMNS` (all None if not measured)."""
    m = result.metrics
    if m is None:
        return dict.fromkeys(METRIC_COLUMNS)
    flat: dict[str, float | None] = {
        "speed_along": along_command(m, params),
        "speed_x": m.speed[0],
        "speed_y": m.speed[1],
        "commanded_speed_x": m.commanded_speed[0],
        "commanded_speed_y": m.commanded_speed[1],
        "speed_error": m.speed_error,
        "speed_ratio": m.speed_ratio,
        "yaw_rate": m.yaw_rate,
        "yaw_rate_error": m.yaw_rate_error,
        "roll_rms": m.roll_rms,
        "pitch_rms": m.pitch_rms,
        "height_rms": m.height_rms,
        "foot_slip": m.foot_slip,
        "cost_of_transport": m.cost_of_transport,
        "phase_error": m.phase_error,
    }
    for k, leg in enumerate(LEG_NAMES):
        flat[f"duty_factor_{leg}"] = None if m.duty_factor is None else m.duty_factor[k]
    return {name: flat[name] for name in METRIC_COLUMNS}


def _mean(values: list[float | None]) -> float | None:
    known = [v for v in values if v is not None and math.isfinite(v)]
    return sum(known) / len(known) if known else None


def score_trial(
    objectives: Sequence[Objective],
    params: GaitParams,
    conditions: Sequence[EpisodeCondition],
    results: Sequence[EpisodeResult],
    *,
    target_speed: float,
) -> TrialOutcome:
    """Score ``params`` from its episodes (one result per condition, in order)."""
    failure: str | None = None
    per_episode: list[tuple[float, ...]] = []
    episodes: list[dict[str, Any]] = []
    flats = []
    for k, (cond, res) in enumerate(zip(conditions, results, strict=True)):
        flats.append(flatten_metrics(res, params))
        reason = res.failure
        values: tuple[float, ...] | None = None
        if reason is None and res.metrics is None:
            reason = "the episode was too short to measure"
        if reason is None and res.metrics is not None:
            try:
                values = tuple(o.value(res.metrics, params, target_speed) for o in objectives)
            except ObjectiveUnavailable as exc:
                reason = str(exc)
        if values is not None and not all(math.isfinite(v) for v in values):
            reason, values = "the objective is not finite", None
        if reason is not None and failure is None:
            failure = f"episode {k} (friction {cond.ground_friction:.2f}): {reason}"
        if values is not None:
            per_episode.append(values)
        episodes.append(
            {
                "oscillator_seed": cond.oscillator_seed,
                "ground_friction": cond.ground_friction,
                "values": None if values is None else list(values),
                "failure": reason,
                "survived": res.survived,
                "wall": res.wall,
            }
        )
    metrics = {name: _mean([f[name] for f in flats]) for name in METRIC_COLUMNS}
    if failure is not None:
        return TrialOutcome(None, None, metrics, failure, episodes)
    n = len(per_episode)
    mean = tuple(sum(v[i] for v in per_episode) / n for i in range(len(objectives)))
    worst = tuple(
        (min if o.direction == "maximize" else max)(v[i] for v in per_episode)
        for i, o in enumerate(objectives)
    )
    return TrialOutcome(mean, worst, metrics, None, episodes)
