"""One simulated run of a parameter schedule, recorded tick by tick, and what is measured on it.

:func:`record` stands the robot up (1 s, not counted), then runs a schedule of parameter sets in a
backend at 300 Hz as fast as the machine allows, and returns the :class:`Recording` of the body:
position, attitude, oscillator phases, foot contacts, the first fall and the gait-quality
metrics of the last parameter set. :func:`pattern_settle_time` and :func:`vertical_settle_time`
measure how a gait transition settles. The experiments of ``gaitlab experiment``
(:mod:`gaitlab.app.experiments`) are built on them.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from gaitlab.app.quality import QualityRecorder
from gaitlab.app.runner import Runner, RunnerSnapshot
from gaitlab.backends.base import Backend
from gaitlab.core.analysis import relative_liftoff_phases
from gaitlab.core.gaits import gait_offsets
from gaitlab.core.params import GaitParams
from gaitlab.errors import GaitlabError
from gaitlab.robot.generator import GaitGenerator
from gaitlab.robot.model import RobotModel

__all__ = [
    "CONTROL_RATE",
    "PATTERN_TOLERANCE",
    "STAND_UP_TIME",
    "BackendFactory",
    "Recording",
    "pattern_settle_time",
    "record",
    "vertical_settle_time",
]

CONTROL_RATE = 300.0
"""The paper's control and simulation rate [Hz]."""
STAND_UP_TIME = 1.0
"""Stand-up before each run [s]; not part of the recorded time."""
PATTERN_TOLERANCE = 0.1
"""Phase tolerance of the gait-transition measurement [rad] (issue: within 0.1 rad)."""

BackendFactory = Callable[[RobotModel], Backend]


@dataclass(frozen=True)
class Recording:
    """One simulated run, sampled every control tick after the stand-up."""

    t: np.ndarray
    """(T,) time since the schedule started [s]."""
    position: np.ndarray
    """(T, 3) body origin in the world [m]."""
    rpy: np.ndarray
    """(T, 3) roll, pitch, yaw [rad], yaw unwrapped."""
    phase: np.ndarray
    """(T, 4) oscillator phases [rad]."""
    contact: np.ndarray
    """(T, 4) foot contacts."""
    fell_at: float | None
    """Time of the first fall [s], or None."""
    fall_reason: str | None
    quality: dict[str, Any] | None = None
    """:class:`~gaitlab.core.metrics.GaitMetrics` (as a dict) of the schedule's last parameter
    set, over its run at full stride; None if that was shorter than the metrics need."""

    @property
    def fell(self) -> bool:
        return self.fell_at is not None

    def window(self, start: float, end: float) -> np.ndarray:
        return (self.t >= start) & (self.t <= end)

    def mean_speed(self, start: float, end: float) -> float:
        """Mean forward (world x) speed between two times [m/s]."""
        i0, i1 = np.searchsorted(self.t, [start, end])
        i1 = min(i1, len(self.t) - 1)
        return float((self.position[i1, 0] - self.position[i0, 0]) / (self.t[i1] - self.t[i0]))


def record(
    model: RobotModel,
    schedule: Sequence[tuple[float, GaitParams]],
    seconds: float,
    *,
    backend_factory: BackendFactory,
    initial: str = "pattern",
    seed: int | None = None,
) -> Recording:
    """Run ``schedule`` (start time [s], parameters) for ``seconds`` after a stand-up."""
    if not schedule or schedule[0][0] != 0.0:
        raise GaitlabError("a schedule starts with the parameters at t = 0")
    samples: list[RunnerSnapshot] = []
    backend = backend_factory(model)
    recorder = QualityRecorder(
        CONTROL_RATE, seconds=seconds, has_contacts=backend.has_physics, mass=model.mass
    )

    def on_tick(snap: RunnerSnapshot) -> None:
        samples.append(snap)
        recorder.add(snap)  # it starts afresh at each parameter change

    try:
        generator = GaitGenerator(
            model, schedule[0][1], dt=1.0 / CONTROL_RATE, initial=initial, seed=seed
        )
        runner = Runner(generator, backend, stand_up_time=STAND_UP_TIME)
        runner.run_for(STAND_UP_TIME)
        # Restart the oscillators so that t = 0 is the first tick of the gait.
        generator.reset(initial=initial, seed=seed)
        pending = list(schedule[1:])
        runner.on_tick = on_tick
        t0 = runner.latest.t
        for _ in range(round(seconds * CONTROL_RATE)):
            t = runner.latest.t - t0
            while pending and t >= pending[0][0] - 1e-9:
                runner.set_params(pending.pop(0)[1])
            runner.step()
    finally:
        backend.close()
    t = np.array([s.t for s in samples]) - t0
    rpy = np.array([s.state.rpy for s in samples])
    rpy[:, 2] = np.unwrap(rpy[:, 2])
    fall = next((s for s in samples if s.fall), None)
    return Recording(
        t=t,
        position=np.array([s.state.base_position for s in samples]),
        rpy=rpy,
        phase=np.array([s.sample.phase[0] if s.sample else np.full(4, np.nan) for s in samples]),
        contact=np.array([s.state.foot_contact for s in samples]),
        fell_at=None if fall is None else float(fall.t - t0),
        fall_reason=None if fall is None else fall.fall,
        quality=None if (m := recorder.measure()) is None else m.as_dict(),
    )


def pattern_settle_time(rec: Recording, gait: str, switch_time: float) -> float | None:
    """Time after ``switch_time`` from which every lift-off cycle matches ``gait``'s Table 1
    relative phases within :data:`PATTERN_TOLERANCE` [s]; None if it never settles."""
    phi = gait_offsets(gait)
    expected = (phi - phi[1]) % (2 * math.pi)
    valid = ~np.isnan(rec.phase[:, 0])
    times, rel = relative_liftoff_phases(rec.t[valid], rec.phase[valid])
    after = times > switch_time
    times, rel = times[after], rel[after]
    err = np.abs(np.angle(np.exp(1j * (rel - expected)))).max(axis=1)
    ok = err < PATTERN_TOLERANCE
    for k in range(len(ok)):
        if ok[k:].all():
            return float(times[k] - switch_time)
    return None


def vertical_settle_time(rec: Recording, switch_time: float, period: float) -> float | None:
    """Time after ``switch_time`` from which the body's vertical oscillation has made 90 % of
    its change from the old gait's level to the new one's [s].

    The oscillation is the RMS of z about its moving mean over one gait cycle of the new gait;
    the old level is its median over the second before the switch, the new level its median over
    the last second. None if it never settles (or the two levels are indistinguishable).
    """
    n = max(3, round(period * CONTROL_RATE))
    z = rec.position[:, 2]
    kernel = np.ones(n) / n
    mean = np.convolve(z, kernel, mode="same")
    rms = np.sqrt(np.convolve((z - mean) ** 2, kernel, mode="same"))
    # Two passes of a length-n window: the last n samples see the zero padding; leave them out.
    valid = np.arange(len(rec.t)) < len(rec.t) - n
    old = float(np.median(rms[rec.window(switch_time - 1.0, switch_time)]))
    new = float(np.median(rms[valid & (rec.t > rec.t[-1] - 1.0)]))
    if abs(old - new) < 1e-4:
        return None
    settled = np.abs(rms - new) <= 0.1 * abs(old - new)
    idx = np.flatnonzero((rec.t > switch_time) & valid)
    for k, i in enumerate(idx):
        if settled[idx[k:]].all():
            return float(rec.t[i] - switch_time)
    return None
