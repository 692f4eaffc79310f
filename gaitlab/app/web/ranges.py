"""Slider ranges and the default body height that fit the robot on the page.

The parameter table's ranges (:data:`~gaitlab.core.params.PARAM_SPECS`) are the same for every
robot: body height 0.05-1.5 m fits no robot, and on the A1 only about 0.11-0.38 m works. The
page instead offers, per robot:

* **body height**: the interval at which the neutral stance is reachable within the joint
  limits (:func:`gaitlab.tune.space.body_height_range`, shared with the tuner);
* **stride length** and **stride height**: from 0 to the largest value for which one full
  cycle of every foot (the trajectory drawn in the scene) stays reachable at the robot's
  standing height, with the other parameters at the table defaults (found by bisection on
  :func:`~gaitlab.robot.generator.preview_cycle`).

The default body height is :attr:`RobotModel.nominal_body_height
<gaitlab.robot.model.RobotModel.nominal_body_height>`: each foot straight below its hip at
75 % of the leg's reach (hip pitch joint to foot), the first of 75, 70, 80, ... % at which the
stance is within the joint limits. For the built-in robots: A1 0.320 m, Aliengo 0.402 m,
Mini Cheetah 0.307 m (``tests/test_web_ranges.py``).

The slider range only limits dragging: a value typed into a parameter's box is checked against
the table and the robot (a stride the legs cannot reach is drawn in magenta and reported).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

from gaitlab.core.params import SPEC_BY_NAME, GaitParams
from gaitlab.robot.generator import preview_cycle
from gaitlab.robot.model import RobotModel
from gaitlab.tune.space import body_height_range

__all__ = ["RobotRanges", "robot_ranges"]

BISECTION_STEPS = 14
"""Bisection steps for the stride limits (resolution: the table's range / 2**14, < 0.02 mm)."""


@dataclass(frozen=True)
class RobotRanges:
    """Slider ranges [m] for one robot, SI units."""

    standing_height: float
    """Default body height [m]: the robot's nominal standing height."""
    body_height: tuple[float, float]
    """Heights [m] at which the neutral stance is feasible."""
    stride_length: tuple[float, float]
    """0 to the longest stride [m] whose cycle is reachable at the standing height."""
    stride_height: tuple[float, float]
    """0 to the highest swing [m] whose cycle is reachable at the standing height."""

    def slider_range(self, name: str) -> tuple[float, float] | None:
        """The robot's range [SI] for parameter ``name``, or None (use the table's)."""
        value = getattr(self, name, None) if name in _RANGED else None
        return value


_RANGED = ("body_height", "stride_length", "stride_height")
_cache: dict[int, tuple[RobotModel, RobotRanges]] = {}
_cache_lock = threading.Lock()


def robot_ranges(model: RobotModel) -> RobotRanges:
    """The page's ranges for ``model`` (computed once per model: about 1 s of IK)."""
    with _cache_lock:
        hit = _cache.get(id(model))
    if hit is not None and hit[0] is model:
        return hit[1]
    standing = model.nominal_body_height
    base = GaitParams(body_height=standing)
    ranges = RobotRanges(
        standing_height=standing,
        body_height=body_height_range(model),
        stride_length=(0.0, _largest_reachable(model, base, "stride_length")),
        stride_height=(0.0, _largest_reachable(model, base, "stride_height")),
    )
    with _cache_lock:
        _cache[id(model)] = (model, ranges)
    return ranges


def _reachable(model: RobotModel, params: GaitParams) -> bool:
    return bool(preview_cycle(model, params, samples=48).ok.all())


def _largest_reachable(model: RobotModel, base: GaitParams, name: str) -> float:
    """The largest value of ``name`` in its table range whose foot cycle is reachable."""
    spec = SPEC_BY_NAME[name]
    good, bad = spec.low, spec.high
    if _reachable(model, base.replace(**{name: bad})):
        return bad
    for _ in range(BISECTION_STEPS):
        mid = 0.5 * (good + bad)
        if _reachable(model, base.replace(**{name: mid})):
            good = mid
        else:
            bad = mid
    return good
