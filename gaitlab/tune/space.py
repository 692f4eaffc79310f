"""The search space: which gait parameters the tuner varies, and within which ranges.

By default the tuner varies the parameters that shape a gait, :data:`DEFAULT_SPACE` (stride
frequency, swing/stance ratio, stride length and height, body height), over their whole range
in :data:`~gaitlab.core.params.PARAM_SPECS`; every other parameter comes from the preset.
``--space NAME=LO:HI`` (display units, as with ``--set`` and in preset files: degrees for
``direction``) narrows one of them, or adds another continuous parameter to the space; a
parameter fixed with ``--set`` is not tuned.

The body height must also be one the robot can stand at (its neutral stance reachable within the
joint limits). The default range is the robot's feasible interval (:func:`body_height_range`)
within the table's range; a ``--space body_height`` outside that interval is refused rather than
clipped. Strides that the legs cannot reach at some height are not predicted here: such a trial
reports unreachable foot targets and is recorded as failed.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

from gaitlab.core.params import PARAM_SPECS, SPEC_BY_NAME, GaitParams, ParamSpec
from gaitlab.errors import GaitlabError
from gaitlab.tune.errors import TuneError

if TYPE_CHECKING:
    from gaitlab.robot.model import RobotModel

__all__ = [
    "DEFAULT_SPACE",
    "SpaceDimension",
    "TuneSpace",
    "body_height_range",
    "parse_space",
]

DEFAULT_SPACE: tuple[str, ...] = (
    "omega_sw",
    "beta",
    "stride_length",
    "stride_height",
    "body_height",
)
"""The parameters tuned when ``--space`` adds none: those that shape a gait."""

BODY_HEIGHT_GRID = 0.005
"""Step of the scan for the robot's feasible body heights [m]."""
BODY_HEIGHT_TOLERANCE = 1e-4
"""Precision of the feasible interval's ends [m]; the interval is shrunk by this much."""

_EXAMPLE = "for example stride_length=0.03:0.12"


@dataclass(frozen=True)
class SpaceDimension:
    """One tuned parameter and its range (SI units, ``low < high``)."""

    name: str
    """Parameter name, a float parameter of :data:`PARAM_SPECS`."""
    low: float
    """Smallest value tried, SI units."""
    high: float
    """Largest value tried, SI units."""

    @property
    def spec(self) -> ParamSpec:
        return SPEC_BY_NAME[self.name]

    def describe(self) -> str:
        """``stride_length 0.03..0.12 m`` (display units)."""
        s = self.spec
        lo, hi = s.to_display(self.low), s.to_display(self.high)
        return f"{self.name} {lo:.6g}..{hi:.6g} {s.shown_unit}".rstrip()


@dataclass(frozen=True)
class TuneSpace:
    """The tuned parameters, in :data:`PARAM_SPECS` order."""

    dimensions: tuple[SpaceDimension, ...]
    """One entry per tuned parameter."""

    def __post_init__(self) -> None:
        if not self.dimensions:
            raise TuneError("the search space is empty: nothing to tune")

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(d.name for d in self.dimensions)

    def apply(self, base: GaitParams, values: Mapping[str, float]) -> GaitParams:
        """``base`` with the tuned values (SI units) put in, validated.

        Raises:
            ParameterError: a value outside its parameter's range.
        """
        return base.replace(**{d.name: float(values[d.name]) for d in self.dimensions})

    def values_of(self, params: GaitParams) -> dict[str, float]:
        """The tuned parameters' values in ``params`` (SI units)."""
        return {d.name: float(getattr(params, d.name)) for d in self.dimensions}

    def as_json(self) -> list[list[object]]:
        """``[[name, low, high], ...]`` in SI units (stored with the study, compared on resume)."""
        return [[d.name, d.low, d.high] for d in self.dimensions]


def body_height_range(model: RobotModel) -> tuple[float, float]:
    """The interval of body heights [m] at which ``model`` can stand, within the table's range.

    The table's range is scanned in :data:`BODY_HEIGHT_GRID` steps for heights that pass
    :meth:`RobotModel.check_body_height`; the run of feasible heights that contains the robot's
    nominal height (else the longest run) is kept, and its ends are refined by bisection and
    moved :data:`BODY_HEIGHT_TOLERANCE` inwards.

    Raises:
        TuneError: the robot cannot stand at any height in the table's range.
    """
    spec = SPEC_BY_NAME["body_height"]
    steps = int(math.floor((spec.high - spec.low) / BODY_HEIGHT_GRID))
    grid = [spec.low + k * BODY_HEIGHT_GRID for k in range(steps + 1)]
    ok = [_stands(model, h) for h in grid]
    runs: list[tuple[int, int]] = []
    start: int | None = None
    for k, good in enumerate([*ok, False]):
        if good and start is None:
            start = k
        elif not good and start is not None:
            runs.append((start, k - 1))
            start = None
    if not runs:
        raise TuneError(f"{model.name}: cannot stand at any body height in the parameter range")
    nominal = model.nominal_body_height
    containing = [r for r in runs if grid[r[0]] <= nominal <= grid[r[1]]]
    first, last = containing[0] if containing else max(runs, key=lambda r: r[1] - r[0])
    low = grid[first] if first == 0 else _edge(model, grid[first - 1], grid[first])
    high = grid[last] if last == len(grid) - 1 else _edge(model, grid[last + 1], grid[last])
    if first != 0:
        low += BODY_HEIGHT_TOLERANCE
    if last != len(grid) - 1:
        high -= BODY_HEIGHT_TOLERANCE
    return low, high


def _stands(model: RobotModel, height: float) -> bool:
    try:
        model.check_body_height(height)
    except GaitlabError:
        return False
    return True


def _edge(model: RobotModel, bad: float, good: float) -> float:
    """The feasible end of the interval between an infeasible and a feasible height."""
    while abs(good - bad) > BODY_HEIGHT_TOLERANCE / 4:
        mid = 0.5 * (good + bad)
        if _stands(model, mid):
            good = mid
        else:
            bad = mid
    return good


def _tunable(name: str) -> ParamSpec:
    spec = SPEC_BY_NAME.get(name)
    if spec is None or spec.kind != "float":
        known = ", ".join(s.name for s in PARAM_SPECS if s.kind == "float")
        what = "unknown parameter" if spec is None else "not a continuous parameter"
        raise TuneError(f"--space {name}: {what} (tunable: {known})")
    return spec


def _fmt(spec: ParamSpec, si: float) -> str:
    return f"{spec.to_display(si):.6g} {spec.shown_unit}".rstrip()


def _parse_one(text: str) -> tuple[str, float, float]:
    """``NAME=LO:HI`` -> (name, low, high) in SI units, checked against the parameter table."""
    name, sep, rng = text.partition("=")
    name = name.strip()
    lo_text, colon, hi_text = rng.partition(":")
    if not sep or not name or not colon:
        raise TuneError(f"--space {text!r}: expected NAME=LO:HI, {_EXAMPLE}")
    spec = _tunable(name)
    try:
        lo, hi = float(lo_text), float(hi_text)
    except ValueError:
        raise TuneError(f"--space {text!r}: LO and HI must be numbers, {_EXAMPLE}") from None
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise TuneError(f"--space {text!r}: LO and HI must be finite numbers")
    if lo >= hi:
        raise TuneError(f"--space {text!r}: LO must be smaller than HI")
    low, high = spec.from_display(lo), spec.from_display(hi)
    tol = 1e-12 * max(1.0, abs(spec.low), abs(spec.high))
    if low < spec.low - tol or high > spec.high + tol:
        raise TuneError(
            f"--space {text!r}: outside the range of {name}, "
            f"[{_fmt(spec, spec.low)}, {_fmt(spec, spec.high)}]"
        )
    return name, max(low, spec.low), min(high, spec.high)


def parse_space(texts: Iterable[str], *, model: RobotModel, fixed: Iterable[str] = ()) -> TuneSpace:
    """The search space: :data:`DEFAULT_SPACE` (less the ``fixed`` names), with each
    ``NAME=LO:HI`` of ``texts`` (display units) narrowing or adding a parameter.

    Raises:
        TuneError: a malformed entry, an unknown or non-continuous name, LO >= HI, a range
            outside the parameter's, a body height the robot cannot stand at, a name given
            twice or also fixed by ``--set``, or an empty space.
    """
    fixed = set(fixed)
    ranges: dict[str, tuple[float, float]] = {}
    given: set[str] = set()
    for text in texts:
        name, low, high = _parse_one(text)
        if name in given:
            raise TuneError(f"--space {name}: given twice")
        if name in fixed:
            raise TuneError(f"--space {name}: also fixed with --set; give one of the two")
        given.add(name)
        ranges[name] = (low, high)
    need_heights = "body_height" in given or (
        "body_height" in DEFAULT_SPACE and "body_height" not in fixed
    )
    stand = body_height_range(model) if need_heights else None
    if "body_height" in given and stand is not None:
        low, high = ranges["body_height"]
        spec = SPEC_BY_NAME["body_height"]
        if low < stand[0] or high > stand[1]:
            raise TuneError(
                f"--space body_height: {model.name} stands only at body heights "
                f"{_fmt(spec, stand[0])}..{_fmt(spec, stand[1])}"
            )
    for name in DEFAULT_SPACE:
        if name in fixed or name in ranges:
            continue
        spec = SPEC_BY_NAME[name]
        if name == "body_height" and stand is not None:
            ranges[name] = stand
        else:
            ranges[name] = (spec.low, spec.high)
    dims = tuple(SpaceDimension(s.name, *ranges[s.name]) for s in PARAM_SPECS if s.name in ranges)
    if not dims:
        raise TuneError("the search space is empty: every parameter is fixed with --set")
    return TuneSpace(dims)
