"""Gait quality, measured: how fast, how straight, how steady, how efficient a gait is.

One definition for every backend and every user of it (the page, the experiments, the tuner).
The input is a window of what the control loop measured (:class:`MotionWindow`, arrays with one
row per tick); a quantity the backend did not measure (foot velocities, joint power, contacts)
is reported as None ("not measured"), never guessed. SI units throughout.

Frames: the world frame is z up. The *heading frame* of a sample is the world frame turned by
the body's yaw at that sample: x forward, y left, so a sidewalk at ψ = 90° has speed (0, v).

Definitions (the names are the keys of :meth:`GaitMetrics.as_dict`):

- ``speed``: (x, y) mean horizontal body velocity in the heading frame, Σ Rz(-yaw_k) Δp_k / T
  over the window's position increments (positions, not a backend's velocity estimate, so every
  backend is measured alike) [m/s].
- ``commanded_speed``: the gait's no-slip velocity: the stride S_L is covered during one stance
  time D·T_cycle (duty factor D = β/(1+β)), in direction ψ, scaled by the mean stride amplitude
  (the runner's ramp): a · S_L / (D T_cycle) · (cos ψ, sin ψ) [m/s].
- ``speed_error`` = |speed - commanded_speed|; ``speed_ratio`` = speed · ĉ / |c| (None when
  nothing is commanded).
- ``yaw_rate``: least-squares slope of the unwrapped yaw [rad/s]; ``yaw_rate_error`` =
  yaw_rate - d |c| / r, the rate the turning radius implies (0 when going straight; None when
  turning on the spot, r = 0, where no radius relates speed and rate).
- ``roll_rms``, ``pitch_rms``: RMS of roll and pitch about their window means [rad];
  ``height_rms``: RMS of the body height about its mean [m].
- ``foot_slip``: mean horizontal speed of the feet in contact [m/s] (needs foot velocities and
  contacts).
- ``cost_of_transport``: Σ max(0, τ·q̇) dt / (m g d), with d the horizontal path length [-]
  (needs joint power and the robot's mass).
- ``duty_factor``: (4,) stance fraction of each foot from its contacts, bounces removed
  (needs contacts).
- ``phase_error``: the largest deviation [rad] of the oscillators' lift-off offsets (each
  leg's lead on LF) from the gait's pattern: whether the CPG holds the pattern. (Lift-offs
  read from contacts are not used: in PyBullet a landing foot bounces, and which bounce is
  "the" lift-off is a guess.)
- ``fell``: the runner detected a fall within the window.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from gaitlab.core.analysis import liftoff_times
from gaitlab.core.gaits import gait_offsets
from gaitlab.core.legs import NUM_LEGS
from gaitlab.core.params import GaitParams

__all__ = ["GRAVITY", "GaitMetrics", "MotionWindow", "commanded_velocity", "measure_quality"]

GRAVITY = 9.81
"""[m/s²]"""
_TWO_PI = 2.0 * math.pi
_REF_LEG = 1
"""LF: its Table 1 offset is 0 in every gait."""


@dataclass(frozen=True)
class MotionWindow:
    """What was measured over a window of ticks (n samples, oldest first)."""

    t: np.ndarray
    """(n,) time [s]."""
    base_position: np.ndarray
    """(n, 3) body origin in the world frame [m]."""
    rpy: np.ndarray
    """(n, 3) body roll, pitch, yaw [rad]."""
    phase: np.ndarray
    """(n, 4) oscillator phases [rad] (stance in [-π, 0))."""
    amplitude: np.ndarray
    """(n,) stride amplitude in force, 0..1."""
    params: GaitParams
    """The parameters in force (the newest, if they changed within the window)."""
    foot_contact: np.ndarray | None = None
    """(n, 4) feet touching the ground, or None if the backend cannot tell."""
    foot_velocity: np.ndarray | None = None
    """(n, 4, 3) foot velocities in the world frame [m/s], or None."""
    joint_power: np.ndarray | None = None
    """(n, 12) mechanical power τ·q̇ per joint [W], or None."""
    mass: float | None = None
    """Total robot mass [kg], or None."""
    fell: bool = False
    """A fall was detected within the window."""

    def __post_init__(self) -> None:
        n = len(self.t)
        if n < 2:
            raise ValueError("a motion window needs at least two samples")
        for name, shape in (("base_position", (n, 3)), ("rpy", (n, 3)), ("phase", (n, 4))):
            if np.shape(getattr(self, name)) != shape:
                got = np.shape(getattr(self, name))
                raise ValueError(f"{name}: expected shape {shape}, got {got}")


@dataclass(frozen=True)
class GaitMetrics:
    """Gait-quality figures over one window; see the module docstring for each definition."""

    speed: tuple[float, float]
    commanded_speed: tuple[float, float]
    speed_error: float
    speed_ratio: float | None
    yaw_rate: float
    yaw_rate_error: float | None
    roll_rms: float
    pitch_rms: float
    height_rms: float
    foot_slip: float | None
    cost_of_transport: float | None
    duty_factor: tuple[float, ...] | None
    phase_error: float | None
    fell: bool
    seconds: float
    """Length of the window [s]."""

    def as_dict(self) -> dict[str, object]:
        """JSON-ready: tuples as lists, None as null."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}


def _rms_about_mean(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean((x - np.mean(x)) ** 2)))


def commanded_velocity(params: GaitParams, amplitude: float = 1.0) -> np.ndarray:
    """(2,) the no-slip body velocity the gait asks for, heading frame [m/s]."""
    stance_time = params.duty_factor * params.cycle_period
    v = amplitude * params.stride_length / stance_time
    return v * np.array([math.cos(params.direction), math.sin(params.direction)])


def _heading_frame_velocity(t: np.ndarray, position: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    step = np.diff(position[:, :2], axis=0)
    mid = np.angle(np.exp(1j * yaw[:-1]) + np.exp(1j * yaw[1:]))  # mean yaw of each step
    c, s = np.cos(mid), np.sin(mid)
    forward = c * step[:, 0] + s * step[:, 1]
    left = -s * step[:, 0] + c * step[:, 1]
    return np.array([forward.sum(), left.sum()]) / (t[-1] - t[0])


def _runs(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Run-length encoding of a boolean series: (starts, lengths, values)."""
    change = np.flatnonzero(np.diff(x.astype(np.int8))) + 1
    starts = np.concatenate([[0], change])
    lengths = np.diff(np.concatenate([starts, [len(x)]]))
    return starts, lengths, x[starts]


def _debounced(contact: np.ndarray, shortest: int) -> np.ndarray:
    """A foot's contact with flicker removed: gaps in stance, then touches in swing, shorter
    than ``shortest`` samples are filled (a sliding foot chatters on and off the ground)."""
    out = contact.copy()
    for value in (False, True):
        starts, lengths, values = _runs(out)
        inner = np.ones(len(starts), dtype=bool)
        inner[[0, -1]] = False  # runs cut by the window's ends are not flicker
        for k in np.flatnonzero((values == value) & (lengths < shortest) & inner):
            out[starts[k] : starts[k] + lengths[k]] = not value
    return out


def debounced_contacts(t: np.ndarray, contact: np.ndarray, params: GaitParams) -> np.ndarray:
    """(n, 4) contacts with bounces removed: gaps and touches shorter than 35 % of the shorter
    of stance and swing are filled (a foot landing in PyBullet bounces for 20-30 ms)."""
    dt = float(np.median(np.diff(t)))
    shorter = min(params.duty_factor, 1.0 - params.duty_factor) * params.cycle_period
    shortest = max(2, int(0.35 * shorter / dt))
    return np.column_stack([_debounced(contact[:, leg], shortest) for leg in range(NUM_LEGS)])


def _phase_error(lifts: list[np.ndarray], params: GaitParams) -> float | None:
    """Largest deviation of each leg's lift-off lead on LF from the pattern, over the reference
    cycles in the window [rad]; None without two reference lift-offs."""
    ref = lifts[_REF_LEG]
    if len(ref) < 2:
        return None
    pattern = gait_offsets(params.gait, params.phase_offsets)
    target = (pattern - pattern[_REF_LEG]) % _TWO_PI
    worst = 0.0
    for k in range(1, len(ref)):
        period = ref[k] - ref[k - 1]
        for leg in range(NUM_LEGS):
            earlier = lifts[leg][lifts[leg] <= ref[k] + 1e-12]
            if len(earlier) == 0:
                return None
            lead = _TWO_PI * (ref[k] - earlier[-1]) / period
            error = abs(math.remainder(lead - target[leg], _TWO_PI))
            worst = max(worst, error)
    return worst


def measure_quality(window: MotionWindow) -> GaitMetrics:
    """The gait-quality figures of ``window`` (see the module docstring)."""
    t = np.asarray(window.t, dtype=float)
    position = np.asarray(window.base_position, dtype=float)
    rpy = np.asarray(window.rpy, dtype=float)
    p = window.params
    seconds = float(t[-1] - t[0])

    speed = _heading_frame_velocity(t, position, rpy[:, 2])
    commanded = commanded_velocity(p, float(np.mean(window.amplitude)))
    norm_c = float(np.linalg.norm(commanded))
    speed_ratio = float(speed @ commanded) / norm_c**2 if norm_c > 1e-9 else None

    yaw = np.unwrap(rpy[:, 2])
    yaw_rate = float(np.polyfit(t - t[0], yaw, 1)[0])
    if p.turn_direction == 0:
        implied: float | None = 0.0
    elif p.turn_radius > 0:
        implied = p.turn_direction * norm_c / p.turn_radius
    else:
        implied = None

    foot_slip = None
    if window.foot_velocity is not None and window.foot_contact is not None:
        contact = np.asarray(window.foot_contact, dtype=bool)
        horizontal = np.linalg.norm(np.asarray(window.foot_velocity)[..., :2], axis=-1)
        foot_slip = float(horizontal[contact].mean()) if contact.any() else 0.0

    cost = None
    if window.joint_power is not None and window.mass:
        dt = np.diff(t)
        positive = np.clip(np.asarray(window.joint_power, dtype=float), 0.0, None).sum(axis=1)
        energy = float(np.sum(0.5 * (positive[:-1] + positive[1:]) * dt))
        path = float(np.sum(np.linalg.norm(np.diff(position[:, :2], axis=0), axis=1)))
        cost = energy / (window.mass * GRAVITY * path) if path > 1e-6 else None

    duty = None
    if window.foot_contact is not None:
        contact = debounced_contacts(t, np.asarray(window.foot_contact, dtype=bool), p)
        duty = tuple(float(v) for v in contact.mean(axis=0))
    lifts = liftoff_times(t, np.asarray(window.phase, dtype=float))

    return GaitMetrics(
        speed=(float(speed[0]), float(speed[1])),
        commanded_speed=(float(commanded[0]), float(commanded[1])),
        speed_error=float(np.linalg.norm(speed - commanded)),
        speed_ratio=speed_ratio,
        yaw_rate=yaw_rate,
        yaw_rate_error=None if implied is None else yaw_rate - implied,
        roll_rms=_rms_about_mean(rpy[:, 0]),
        pitch_rms=_rms_about_mean(rpy[:, 1]),
        height_rms=_rms_about_mean(position[:, 2]),
        foot_slip=foot_slip,
        cost_of_transport=cost,
        duty_factor=duty,
        phase_error=_phase_error(lifts, p),
        fell=bool(window.fell),
        seconds=seconds,
    )
