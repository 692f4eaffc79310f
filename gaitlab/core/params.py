"""Every tunable gait parameter, defined once.

:data:`PARAM_SPECS` is the single table of names, units, defaults, ranges and help texts. The
:class:`GaitParams` dataclass, preset validation, the ``--set NAME=VALUE`` command-line option
and the web sliders all read it.

Values inside :class:`GaitParams` are SI (m, rad, s). Preset files, the command line and the UI
show a few parameters in friendlier *display units* (``direction`` in degrees). The conversion
between the two happens only in :meth:`ParamSpec.to_display` / :meth:`ParamSpec.from_display`.

The table ends with the gains of two optional feedbacks that are not in the paper (its gait is
open loop): posture (``posture_*``, levelling from the measured roll and pitch) and heading
(``heading_*``, yaw from the measured heading); see :mod:`gaitlab.core.feedback`. Their gains
default to 0, so a preset without them runs the paper's open loop bit for bit.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from gaitlab.errors import ParameterError

__all__ = [
    "GAIT_NAMES",
    "PARAM_SPECS",
    "SPEC_BY_NAME",
    "GaitParams",
    "ParamSpec",
    "params_from_display",
    "parse_number",
    "apply_assignments",
    "parse_assignment",
]

GAIT_NAMES: tuple[str, ...] = ("walk", "trot", "pace", "gallop", "custom")
"""Gait patterns: Table 1 in table order ("gallop" is, by the usual naming, a bound), then
"custom", which takes its phase offsets from the ``phase_offsets`` parameter."""

ParamKind = Literal["float", "int", "choice", "offsets"]


@dataclass(frozen=True)
class ParamSpec:
    """Definition of one tunable parameter."""

    name: str
    """Key used in preset files, with ``--set`` and as the UI widget id."""
    kind: ParamKind
    """"float" (continuous), "int" / "choice" (one of ``choices``), or "offsets" (None or four
    phase offsets in rad, one per leg)."""
    default: float | int | str
    """Default value, SI units."""
    unit: str
    """SI unit of the value inside :class:`GaitParams` ("" for dimensionless)."""
    label: str
    """Short human label, with the paper's symbol."""
    help: str
    """One or two sentences for tooltips and ``--help``."""
    low: float = -math.inf
    """Smallest allowed value, SI units (float parameters)."""
    high: float = math.inf
    """Largest allowed value, SI units (float parameters)."""
    choices: tuple[Any, ...] = ()
    """Allowed values ("int" and "choice" parameters)."""
    display_unit: str | None = None
    """Unit shown in files, CLI and UI when it differs from ``unit``."""
    display_scale: float = 1.0
    """display value = SI value * display_scale."""
    step: float = 0.0
    """Slider step in display units (0: let the UI choose)."""
    advanced: bool = False
    """Shown in the UI's "advanced" folder (CPG internals)."""
    feedback: bool = False
    """A feedback gain or limit beyond the paper (the UI's "Feedback" folder)."""

    @property
    def shown_unit(self) -> str:
        """The unit of the display value."""
        return self.display_unit if self.display_unit is not None else self.unit

    def to_display(self, value: Any) -> Any:
        """SI value -> display value (the only place units are converted).

        The display value is chosen among the nearest floats so that :meth:`from_display`
        gives back exactly ``value``: a preset saved in degrees loads bit-identical radians.
        """
        if self.kind == "offsets" and value is not None:
            return tuple(self._scale_exact(float(v)) for v in value)
        if self.kind == "float" and self.display_scale != 1.0:
            return self._scale_exact(float(value))
        return value

    def _snap(self, si: float) -> float:
        """Snap to the nearest value that a display value converts to exactly (<= 1 ulp away),
        so that SI -> display -> SI is the identity and presets round-trip bit for bit."""
        if self.display_scale == 1.0:
            return si
        return (si * self.display_scale) / self.display_scale

    def _scale_exact(self, si: float) -> float:
        shown = si * self.display_scale
        candidates = [shown]
        up = down = shown
        for _ in range(8):
            up, down = math.nextafter(up, math.inf), math.nextafter(down, -math.inf)
            candidates += [up, down]
        exact = [c for c in candidates if c / self.display_scale == si]
        # The shortest decimal among the exact ones: 15 deg shows as 15.0, not 14.999999999999998.
        return min(exact, key=lambda c: len(repr(c))) if exact else shown

    def from_display(self, value: Any) -> Any:
        """Display value -> SI value (the only place units are converted)."""
        if self.kind == "offsets" and value is not None:
            return tuple(float(v) / self.display_scale for v in value)
        if self.kind == "float" and self.display_scale != 1.0:
            return float(value) / self.display_scale
        return value

    @property
    def display_low(self) -> float:
        return self.low * self.display_scale

    @property
    def display_high(self) -> float:
        return self.high * self.display_scale

    def check(self, value: Any) -> Any:
        """Validate an SI value and return it normalised (float/int/str).

        Raises:
            ParameterError: naming this parameter, for a wrong type, NaN/inf or out-of-range value.
        """
        if self.kind == "float":
            _check_number(self, value)
            v = float(value)
            # A tiny tolerance absorbs the round trip through display units (deg <-> rad).
            tol = 1e-12 * max(1.0, abs(self.low), abs(self.high))
            if v < self.low - tol or v > self.high + tol:
                raise ParameterError(
                    f"{self.name}: {self._fmt(v)} is outside the allowed range "
                    f"[{self._fmt(self.low)}, {self._fmt(self.high)}]"
                )
            v = min(max(v, self.low), self.high)
            return self._snap(v)
        if self.kind == "offsets":
            if value is None:
                return None
            values = _check_offsets_shape(self, value)
            for v in values:
                if v < self.low or v > self.high:
                    raise ParameterError(
                        f"{self.name}: offset {self._fmt(v)} is outside "
                        f"[{self._fmt(self.low)}, {self._fmt(self.high)}]"
                    )
            return tuple(self._snap(v) for v in values)
        if self.kind == "int":
            if isinstance(value, bool) or not isinstance(value, int):
                raise ParameterError(
                    f"{self.name}: expected an integer, got {type(value).__name__} {value!r}"
                )
        elif not isinstance(value, str):
            raise ParameterError(
                f"{self.name}: expected a string, got {type(value).__name__} {value!r}"
            )
        if value not in self.choices:
            allowed = ", ".join(str(c) for c in self.choices)
            raise ParameterError(f"{self.name}: {value!r} is not one of {allowed}")
        return value

    def _fmt(self, si_value: float) -> str:
        return f"{self.to_display(si_value):.6g} {self.shown_unit}".rstrip()

    def parse_text(self, text: str) -> Any:
        """Parse a command-line string in display units into an SI value (validated)."""
        text = text.strip()
        if self.kind == "float":
            return self.check(self.from_display(parse_number(text, self.name)))
        if self.kind == "offsets":
            parts = text.replace(",", " ").split()
            try:
                values = tuple(parse_number(p, self.name) for p in parts)
            except ParameterError:
                raise ParameterError(f"{self.name}: {text!r} is not four numbers") from None
            return self.check(self.from_display(_check_offsets_shape(self, values)))
        if self.kind == "int":
            try:
                v = int(text)
            except ValueError:
                raise ParameterError(f"{self.name}: {text!r} is not an integer") from None
            return self.check(v)
        return self.check(text)


_DEG = 180.0 / math.pi

PARAM_SPECS: tuple[ParamSpec, ...] = (
    ParamSpec(
        "gait", "choice", "trot", "", "Gait pattern",
        "Phase pattern of Table 1. 'gallop' puts both front legs and both hind legs in phase: "
        "a bound. 'custom' uses phase_offsets.",
        choices=GAIT_NAMES,
    ),
    ParamSpec(
        "phase_offsets", "offsets", None, "rad", "Custom phase offsets φ",
        "Four phase offsets RF LF RH LH (Table 1 convention) used when gait is 'custom'; "
        "a leg with a larger offset lifts off earlier by that fraction of the cycle.",
        low=-2 * math.pi, high=2 * math.pi, display_unit="deg", display_scale=_DEG,
        advanced=True,
    ),
    ParamSpec(
        "omega_sw", "float", 4 * math.pi, "rad/s", "Stride frequency ω_sw",
        "Oscillator angular speed in stance; swing runs beta times faster. "
        "Cycle period = (pi/omega_sw)(1 + 1/beta).",
        low=0.5 * math.pi, high=8 * math.pi, step=0.05,
    ),
    ParamSpec(
        "beta", "float", 2.0, "", "Swing/stance speed ratio β",
        "The oscillator turns beta times faster in swing than in stance, so the duty factor "
        "(stance fraction) is beta/(1+beta).",
        low=0.5, high=4.0, step=0.05,
    ),
    ParamSpec(
        "alpha", "float", 100.0, "1/s", "Convergence rate α",
        "How fast each oscillator returns to its limit cycle.",
        low=1.0, high=300.0, step=1.0, advanced=True,
    ),
    ParamSpec(
        "mu", "float", 1.0, "", "Amplitude² μ",
        "Square of the limit-cycle radius (the phase does not depend on it).",
        low=0.1, high=4.0, step=0.05, advanced=True,
    ),
    ParamSpec(
        "a", "float", 100.0, "", "Stance/swing switch sharpness a",
        "Steepness of the sigmoid that switches the oscillator speed between stance and swing.",
        low=1.0, high=300.0, step=1.0, advanced=True,
    ),
    ParamSpec(
        "eta", "float", 1.0, "1/s", "Coupling η",
        "Coupling gain between the four oscillators; larger locks the gait pattern faster, "
        "0 decouples the legs.",
        low=0.0, high=4.0, step=0.05, advanced=True,
    ),
    ParamSpec(
        "stride_length", "float", 0.06, "m", "Stride length S_L",
        "Distance a foot travels along the ground during stance.",
        low=0.0, high=0.3, step=0.005,
    ),
    ParamSpec(
        "stride_height", "float", 0.06, "m", "Stride height S_H",
        "Apex height of the swing foot above the stance line.",
        low=0.0, high=0.2, step=0.005,
    ),
    ParamSpec(
        "direction", "float", 0.0, "rad", "Direction ψ (sidewalk)",
        "Direction of travel in the body frame: 0 forward, 90 left, -90 right, 180 backward.",
        low=-math.pi, high=math.pi, display_unit="deg", display_scale=_DEG, step=1.0,
    ),
    ParamSpec(
        "turn_radius", "float", 0.5, "m", "Turning radius r",
        "Radius of the turn about a centre beside the body (used when turn_direction is not 0); "
        "0 turns on the spot.",
        low=0.0, high=10.0, step=0.05,
    ),
    ParamSpec(
        "turn_direction", "int", 0, "", "Turning direction d",
        "+1 turns counter-clockwise seen from above (to the left), -1 clockwise, 0 straight.",
        choices=(-1, 0, 1),
    ),
    ParamSpec(
        "body_height", "float", 0.27, "m", "Body height",
        "Height of the body origin above flat ground in the neutral stance (P_idle).",
        low=0.05, high=1.5, step=0.005,
    ),
    # Feedback beyond the paper (whose gait is open loop); all off by default (gain 0).
    ParamSpec(
        "posture_gain", "float", 0.0, "", "Posture gain k_att (feedback)",
        "Not in the paper: levels the body from the measured roll and pitch (IMU). Each foot's "
        "height is set as if the body were turned back by this fraction of its tilt (1 levels "
        "a static tilt fully); 0 is the paper's open loop.",
        low=0.0, high=1.5, step=0.05, feedback=True,
    ),
    ParamSpec(
        "posture_rate_gain", "float", 0.0, "s", "Posture rate gain k_rate (feedback)",
        "Not in the paper: adds this times the measured roll and pitch rates (gyro) to the "
        "levelling angle, which damps rocking (the bound needs it); 0 is off.",
        low=0.0, high=0.2, step=0.005, feedback=True,
    ),
    ParamSpec(
        "posture_max_angle", "float", 15.0 / _DEG, "rad", "Posture correction limit",
        "Largest levelling angle the posture feedback applies, per axis.",
        low=0.0, high=30.0 / _DEG, display_unit="deg", display_scale=_DEG, step=0.5,
        feedback=True,
    ),
    ParamSpec(
        "heading_gain", "float", 0.0, "1/s", "Heading gain k_yaw (feedback)",
        "Not in the paper: holds the commanded heading (straight: the heading at the start; "
        "turning: it integrates the commanded yaw rate) by adding this times the heading error "
        "to the turning rate; 0 is off.",
        low=0.0, high=20.0, step=0.1, feedback=True,
    ),
    ParamSpec(
        "heading_max_rate", "float", 30.0 / _DEG, "rad/s", "Heading correction limit",
        "Largest yaw rate the heading feedback adds.",
        low=0.0, high=120.0 / _DEG, display_unit="deg/s", display_scale=_DEG, step=1.0,
        feedback=True,
    ),
)  # fmt: skip

SPEC_BY_NAME: Mapping[str, ParamSpec] = {s.name: s for s in PARAM_SPECS}


def _default(name: str) -> Any:
    return field(default=SPEC_BY_NAME[name].default)


@dataclass(frozen=True)
class GaitParams:
    """One complete, validated set of gait parameters (SI units). Immutable.

    Change values with ``dataclasses.replace(params, stride_length=0.08)`` or
    :meth:`replace`; every construction is validated against :data:`PARAM_SPECS`.
    """

    gait: str = _default("gait")
    """Gait pattern name, one of :data:`GAIT_NAMES` (Table 1, or "custom")."""
    phase_offsets: tuple[float, float, float, float] | None = _default("phase_offsets")
    """Custom phase offsets φ_i [rad] in leg order RF, LF, RH, LH; only with gait "custom"."""
    omega_sw: float = _default("omega_sw")
    """Oscillator angular speed in stance, ω_sw [rad/s]."""
    beta: float = _default("beta")
    """Swing/stance speed ratio β [-]; duty factor = β/(1+β)."""
    alpha: float = _default("alpha")
    """Convergence rate to the limit cycle, α [1/s]."""
    mu: float = _default("mu")
    """Square of the limit-cycle radius, μ [-]."""
    a: float = _default("a")
    """Sharpness of the stance/swing frequency switch (eq. 4) [-]."""
    eta: float = _default("eta")
    """Coupling gain between oscillators, η [1/s]."""
    stride_length: float = _default("stride_length")
    """Stride length S_L [m]."""
    stride_height: float = _default("stride_height")
    """Stride height S_H [m]."""
    direction: float = _default("direction")
    """Sidewalk direction ψ in the body frame [rad]; 0 forward, +π/2 left."""
    turn_radius: float = _default("turn_radius")
    """Turning radius r [m]."""
    turn_direction: int = _default("turn_direction")
    """Turning direction d: +1 counter-clockwise (positive yaw), -1 clockwise, 0 straight."""
    body_height: float = _default("body_height")
    """Height of the body origin above the ground in the neutral stance [m]."""
    posture_gain: float = _default("posture_gain")
    """Posture feedback (not in the paper): levelling angle per radian of measured tilt [-]."""
    posture_rate_gain: float = _default("posture_rate_gain")
    """Posture feedback: levelling angle per rad/s of measured roll/pitch rate [s]."""
    posture_max_angle: float = _default("posture_max_angle")
    """Posture feedback: largest levelling angle, per axis [rad]."""
    heading_gain: float = _default("heading_gain")
    """Heading feedback (not in the paper): yaw rate added per radian of heading error [1/s]."""
    heading_max_rate: float = _default("heading_max_rate")
    """Heading feedback: largest yaw rate it adds [rad/s]."""

    def __post_init__(self) -> None:
        for spec in PARAM_SPECS:
            object.__setattr__(self, spec.name, spec.check(getattr(self, spec.name)))
        if (self.gait == "custom") != (self.phase_offsets is not None):
            raise ParameterError(
                "phase_offsets: give four offsets together with gait 'custom', and only then"
            )

    def replace(self, **changes: Any) -> GaitParams:
        """A copy with some values changed (SI units), validated."""
        unknown = set(changes) - set(SPEC_BY_NAME)
        if unknown:
            raise ParameterError(_unknown_message(sorted(unknown)[0]))
        return dataclasses.replace(self, **changes)

    def to_display(self) -> dict[str, Any]:
        """All values in display units (degrees for ``direction``), keyed by parameter name."""
        return {s.name: s.to_display(getattr(self, s.name)) for s in PARAM_SPECS}

    @property
    def posture_feedback(self) -> bool:
        """The posture feedback is on (a non-zero posture gain)."""
        return self.posture_gain > 0.0 or self.posture_rate_gain > 0.0

    @property
    def heading_feedback(self) -> bool:
        """The heading feedback is on (a non-zero heading gain)."""
        return self.heading_gain > 0.0

    @property
    def duty_factor(self) -> float:
        """Stance fraction of the cycle, β/(1+β)."""
        return self.beta / (1.0 + self.beta)

    @property
    def cycle_period(self) -> float:
        """Duration of one gait cycle [s]: stance π/ω_sw plus swing π/(β ω_sw)."""
        return math.pi / self.omega_sw * (1.0 + 1.0 / self.beta)

    @property
    def cycle_frequency(self) -> float:
        """Gait cycle frequency [Hz]."""
        return 1.0 / self.cycle_period


def _unknown_message(name: str) -> str:
    known = ", ".join(SPEC_BY_NAME)
    return f"{name}: unknown parameter (known: {known})"


def params_from_display(values: Mapping[str, Any], *, base: GaitParams | None = None) -> GaitParams:
    """Build parameters from display-unit values (as in preset files), on top of ``base``.

    Raises:
        ParameterError: naming the first unknown key, wrongly typed or out-of-range value.
    """
    base = base if base is not None else GaitParams()
    si: dict[str, Any] = {}
    for name, value in values.items():
        spec = SPEC_BY_NAME.get(name)
        if spec is None:
            raise ParameterError(_unknown_message(name))
        if spec.kind == "float":
            # Type-check before unit conversion so that a string is reported as such.
            _check_number(spec, value)
        elif spec.kind == "offsets" and value is not None:
            value = _check_offsets_shape(spec, value)
        si[name] = spec.check(spec.from_display(value))
    return dataclasses.replace(base, **si)


def _check_number(spec: ParamSpec, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        kind = type(value).__name__
        raise ParameterError(f"{spec.name}: expected a number, got {kind} {value!r}")
    if not math.isfinite(float(value)):
        raise ParameterError(f"{spec.name}: value must be finite, got {value}")


def _check_offsets_shape(spec: ParamSpec, value: Any) -> tuple[float, ...]:
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != 4:
        raise ParameterError(
            f"{spec.name}: expected four numbers (one per leg, RF LF RH LH), got {value!r}"
        )
    out = []
    for v in value:
        _check_number(spec, v)
        out.append(float(v))
    return tuple(out)


_NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")
"""Exactly one decimal number: digits, an optional point and exponent (no ``_``, no ``inf``)."""


def parse_number(text: str, name: str) -> float:
    """``text`` as exactly one finite decimal number, or an error naming ``name``.

    Stricter than ``float()``, which also takes ``1_000``, ``inf`` and ``nan``: a value a person
    typed is either read exactly as written or refused (``0.1.2``, ``abc``, ``1e9x``).

    Raises:
        ParameterError: ``text`` is not exactly one finite number.
    """
    stripped = text.strip()
    if not _NUMBER.fullmatch(stripped):
        if not stripped:
            raise ParameterError(f"{name}: nothing typed (write a number like 0.25 or 1e-3)")
        raise ParameterError(f"{name}: {stripped!r} is not a number (write it like 0.25 or 1e-3)")
    value = float(stripped)
    if not math.isfinite(value):
        raise ParameterError(f"{name}: {stripped} is too large to be a number here")
    return value


def parse_assignment(text: str) -> tuple[str, Any]:
    """Parse ``NAME=VALUE`` (display units) into ``(name, SI value)``.

    Raises:
        ParameterError: for a missing ``=``, an unknown name or an invalid value.
    """
    name, sep, raw = text.partition("=")
    name = name.strip()
    if not sep or not name:
        raise ParameterError(f"{text!r}: expected NAME=VALUE, for example stride_length=0.08")
    spec = SPEC_BY_NAME.get(name)
    if spec is None:
        raise ParameterError(_unknown_message(name))
    return name, spec.parse_text(raw)


def apply_assignments(params: GaitParams, texts: Iterable[str]) -> GaitParams:
    """``params`` with ``NAME=VALUE`` overrides (``--set``) applied; giving ``phase_offsets``
    without ``gait`` selects ``gait=custom``.

    Raises:
        ParameterError: a malformed assignment or an invalid value; nothing changes.
    """
    changes = dict(parse_assignment(text) for text in texts)
    if "phase_offsets" in changes and "gait" not in changes:
        changes["gait"] = "custom"
    return params.replace(**changes)
