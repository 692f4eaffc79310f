"""What a control tick publishes: :class:`RunnerSnapshot`, and the record it is built from.

The control loop (:class:`gaitlab.app.runner.Runner`) publishes each tick's values as a tuple in
the order of the snapshot's fields (:data:`RECORD_FIELDS`): building the frozen dataclass itself
cost the loop 2-3 us a tick at 300 Hz, for observers that look at one tick in ten. Observers get
the snapshot, built on first read (:func:`snapshot_of`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from gaitlab.app.modes import RunMode
from gaitlab.backends.base import RobotState
from gaitlab.core.feedback import FeedbackOutput
from gaitlab.core.params import GaitParams
from gaitlab.frozen import frozen_instance
from gaitlab.robot.generator import GaitSample

__all__ = [
    "RECORD_ERROR",
    "RECORD_FIELDS",
    "RECORD_STATE",
    "RunnerSnapshot",
    "snapshot_of",
    "with_error",
]


@dataclass(frozen=True)
class RunnerSnapshot:
    """The state of the loop after one tick. Immutable; replaced as a whole every tick."""

    tick: int
    """Ticks since the last reset."""
    t: float
    """Backend time [s] (simulated time in a simulator)."""
    mode: RunMode
    params: GaitParams
    """The parameters in force during this tick."""
    sample: GaitSample | None
    """The generator's output this tick (None while standing up or paused)."""
    q_target: np.ndarray
    """(4, 3) joint targets sent to the backend this tick [rad]."""
    state: RobotState
    """What the backend measured."""
    overruns: int
    """Real-time ticks that finished after their deadline, since the last reset."""
    tick_rate: float
    """Achieved control rate [Hz] (real-time mode; the nominal rate when running fast)."""
    ik_failures: int
    """Ticks in which some leg's target was unreachable or outside its joint limits."""
    amplitude: float
    """Fraction of the stride in force, 0 (standing) .. 1 (full gait)."""
    fall: str | None
    """Why the robot is considered fallen, or None."""
    error: str | None = None
    """The last error the loop caught (it keeps running), or None."""
    feedback: FeedbackOutput | None = None
    """What the posture and heading feedback did this tick, or None while it is off."""
    path_length: float = 0.0
    """Length of the path the base walked since the last reset, in the ground plane [m]
    (:attr:`distance` is the straight line from the start)."""
    jitter_p99: float = 0.0
    """Real-time mode: 99th percentile of how late a tick started after its deadline [s],
    over the last second (0 when running as fast as possible)."""

    @property
    def distance(self) -> float:
        """Distance of the base from the start, in the ground plane [m]."""
        return float(np.hypot(*self.state.base_position[:2]))

    @property
    def heading(self) -> float:
        """Yaw of the base [rad]."""
        return float(self.state.rpy[2])


RECORD_FIELDS = tuple(field.name for field in dataclasses.fields(RunnerSnapshot))
"""The order of a tick's record (``Runner._publish``): the snapshot's fields."""
RECORD_STATE = RECORD_FIELDS.index("state")
RECORD_ERROR = RECORD_FIELDS.index("error")


def snapshot_of(record: tuple[Any, ...]) -> RunnerSnapshot:
    """The snapshot of a tick's record, built without the dataclass ``__init__``
    (:mod:`gaitlab.frozen`; tests/test_runner_snapshots.py checks that no field is missing)."""
    return frozen_instance(RunnerSnapshot, dict(zip(RECORD_FIELDS, record, strict=True)))


def with_error(record: tuple[Any, ...], error: str) -> tuple[Any, ...]:
    """``record`` with its error field replaced."""
    return (*record[:RECORD_ERROR], error, *record[RECORD_ERROR + 1 :])
