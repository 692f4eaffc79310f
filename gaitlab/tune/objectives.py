"""What the tuner optimises: objectives built from the gait-quality metrics.

Every objective is a function of one episode's :class:`~gaitlab.core.metrics.GaitMetrics` (the
one definition of the metrics), the parameters in force and the target speed v* (``--target-
speed``). The commanded direction is ĉ = (cos ψ, sin ψ) in the heading frame (ψ the sidewalk
direction), so a preset that walks sideways is tuned along its own direction.

- ``speed`` (maximise) [m/s]: v_c = speed · ĉ, the mean speed along the commanded direction.
- ``tracking`` (minimise) [m/s]: |speed − v* ĉ| + r |yaw_rate − d v*/r| when turning (d ≠ 0,
  radius r > 0): the speed error, plus the yaw-rate error as the tangential speed it means at
  the turning radius. Turning on the spot (r = 0) gives no speed target and is refused.
- ``efficiency`` (minimise) [-]: cost_of_transport + 5 s(v_c), where s(v) = max(0, v* − v)/v*
  is the relative shortfall of the speed below the target.
- ``stability`` (minimise) [rad]: √(roll_rms² + pitch_rms²) + 1 rad · s(v_c): the body's RMS
  tilt, with a speed below the target penalised (a 10 % shortfall costs 0.1 rad, several times
  a good trot's tilt).

The shortfall is a penalty rather than an Optuna constraint so that every sampler (CMA-ES
included) handles it alike and the best trial is simply the best value.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

from gaitlab.core.metrics import GaitMetrics
from gaitlab.core.params import GaitParams
from gaitlab.tune.errors import TuneError

__all__ = [
    "OBJECTIVES",
    "Objective",
    "ObjectiveUnavailable",
    "along_command",
    "check_objectives",
    "parse_objectives",
]

EFFICIENCY_SHORTFALL_WEIGHT = 5.0
"""Cost-of-transport penalty per unit of relative speed shortfall [-]."""
STABILITY_SHORTFALL_WEIGHT = 1.0
"""Tilt penalty per unit of relative speed shortfall [rad]."""
MAX_TARGET_SPEED = 5.0
"""Largest accepted --target-speed [m/s]."""


class ObjectiveUnavailable(TuneError):
    """The objective needs a metric the backend does not measure (it is None)."""


@dataclass(frozen=True)
class Objective:
    """One objective: its name, whether larger is better, unit and definition."""

    name: str
    """As given to ``--objective``."""
    direction: Literal["maximize", "minimize"]
    """Optuna's study direction."""
    unit: str
    """Unit of the value ("" dimensionless)."""
    summary: str
    """One line for ``--help`` and the report."""
    value: Callable[[GaitMetrics, GaitParams, float], float]
    """(metrics, params, target speed [m/s]) -> objective value; raises ObjectiveUnavailable."""

    def better(self, a: float, b: float) -> bool:
        """Whether value ``a`` is strictly better than ``b``."""
        return a > b if self.direction == "maximize" else a < b

    def format(self, value: float) -> str:
        return f"{value:.4g} {self.unit}".rstrip()


def along_command(metrics: GaitMetrics, params: GaitParams) -> float:
    """Mean speed along the commanded direction ĉ = (cos ψ, sin ψ) [m/s]."""
    vx, vy = metrics.speed
    return vx * math.cos(params.direction) + vy * math.sin(params.direction)


def _shortfall(speed: float, target: float) -> float:
    return max(0.0, target - speed) / target


def _speed(m: GaitMetrics, p: GaitParams, target: float) -> float:
    return along_command(m, p)


def _tracking(m: GaitMetrics, p: GaitParams, target: float) -> float:
    ex = m.speed[0] - target * math.cos(p.direction)
    ey = m.speed[1] - target * math.sin(p.direction)
    error = math.hypot(ex, ey)
    if p.turn_direction != 0:
        if p.turn_radius <= 0:
            raise ObjectiveUnavailable("tracking: turning on the spot gives no speed to track")
        rate = p.turn_direction * target / p.turn_radius
        error += p.turn_radius * abs(m.yaw_rate - rate)
    return error


def _efficiency(m: GaitMetrics, p: GaitParams, target: float) -> float:
    if m.cost_of_transport is None:
        raise ObjectiveUnavailable("efficiency: the cost of transport was not measured")
    return m.cost_of_transport + EFFICIENCY_SHORTFALL_WEIGHT * _shortfall(
        along_command(m, p), target
    )


def _stability(m: GaitMetrics, p: GaitParams, target: float) -> float:
    tilt = math.hypot(m.roll_rms, m.pitch_rms)
    return tilt + STABILITY_SHORTFALL_WEIGHT * _shortfall(along_command(m, p), target)


OBJECTIVES: dict[str, Objective] = {
    o.name: o
    for o in (
        Objective("speed", "maximize", "m/s", "mean speed along the commanded direction", _speed),
        Objective(
            "tracking",
            "minimize",
            "m/s",
            "error of the velocity from --target-speed along the command (and of the yaw rate "
            "when turning)",
            _tracking,
        ),
        Objective(
            "efficiency",
            "minimize",
            "",
            "cost of transport, speed below --target-speed penalised",
            _efficiency,
        ),
        Objective(
            "stability",
            "minimize",
            "rad",
            "RMS body tilt (roll, pitch), speed below --target-speed penalised",
            _stability,
        ),
    )
}
"""The objectives by name."""


def parse_objectives(text: str) -> tuple[Objective, ...]:
    """``speed`` or ``speed,efficiency`` -> the objectives, in the order given.

    Raises:
        TuneError: an empty, unknown or repeated name.
    """
    names = [n.strip() for n in text.split(",")]
    known = ", ".join(OBJECTIVES)
    out: list[Objective] = []
    for name in names:
        if name not in OBJECTIVES:
            shown = name or text
            raise TuneError(f"--objective {shown!r}: unknown objective (known: {known})")
        if any(o.name == name for o in out):
            raise TuneError(f"--objective {text!r}: {name} is given twice")
        out.append(OBJECTIVES[name])
    return tuple(out)


def check_objectives(
    objectives: tuple[Objective, ...], params: GaitParams, *, target_speed: float
) -> None:
    """Refuse a request no episode could score: a bad target speed, or tracking a turn on the
    spot.

    Raises:
        TuneError: naming the option.
    """
    if not (math.isfinite(target_speed) and 0 < target_speed <= MAX_TARGET_SPEED):
        raise TuneError(
            f"--target-speed: must be a speed in (0, {MAX_TARGET_SPEED:g}] m/s, got {target_speed}"
        )
    tracking = any(o.name == "tracking" for o in objectives)
    if tracking and params.turn_direction != 0 and params.turn_radius <= 0:
        raise TuneError(
            "--objective tracking: the preset turns on the spot (turn_radius 0), which has "
            "no speed to track; set a turn_radius"
        )
