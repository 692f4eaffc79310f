"""One evaluated episode: a gait run in PyBullet and measured with the gait-quality metrics.

An episode starts the oscillators from a random state (seeded) and stands the robot up
(:data:`STAND_UP_TIME`, not counted) while they run, at zero stride: the gait then begins at a
random point of its cycle, its pattern still settling (from a random state the CPG locks to
within 0.1 rad in 1-3 s; a Table 2 trot started from a random state at the first step of its
stride ramp falls in about one start in eight). The gait then runs for ``seconds``: the stride
ramp (0.5 s) and the measured part. The metrics (:class:`~gaitlab.app.quality.QualityRecorder`)
cover the whole gait at full stride. The episode ends early, as a failure, when the robot falls
or a foot target is unreachable or outside the joint limits (the runner then holds the leg: the
gait is not the one asked for).

:func:`episode_conditions` makes a trial robust: episode k of ``--seed`` s starts its
oscillators from a seed drawn from ``SeedSequence([s, k])`` and walks on ground whose friction
is the default varied by up to ±:data:`FRICTION_SPREAD`, drawn from the same sequence, so the
same ``--seed`` gives the same episodes (every trial, and the baseline, sees the same ones).

Worker processes keep one PyBullet backend per robot and reuse it: a backend reset gives a
bit-identical episode (checked in the tests), and building one costs more than a short episode
(0.1-0.4 s against 0.2-1 s).
"""

from __future__ import annotations

import logging
import os
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from gaitlab.app.quality import QualityRecorder
from gaitlab.app.runner import Runner, RunnerSnapshot
from gaitlab.backends.base import Backend
from gaitlab.backends.pybullet_backend import DEFAULT_GROUND_FRICTION
from gaitlab.core.legs import LEG_NAMES
from gaitlab.core.metrics import GaitMetrics
from gaitlab.core.params import GaitParams
from gaitlab.errors import GaitlabError
from gaitlab.realtime import freeze_heap
from gaitlab.robot.generator import GaitGenerator
from gaitlab.robot.model import RobotModel

__all__ = [
    "FRICTION_SPREAD",
    "MIN_EPISODE_SECONDS",
    "EpisodeCondition",
    "EpisodeJob",
    "EpisodeResult",
    "BackendCache",
    "episode_conditions",
    "evaluate_job",
    "init_local_worker",
    "quiet_logs",
    "run_episode",
]

STAND_UP_TIME = 1.0
"""Stand-up before the gait [s] (not counted in ``seconds``)."""
FRICTION_SPREAD = 0.2
"""Ground friction of an episode: the default times 1 ± up to this fraction."""
MIN_EPISODE_SECONDS = 1.0
"""Shortest gait time [s]: the 0.5 s stride ramp plus the metrics' shortest window."""
STOP_CHECK_TICKS = 30
"""An episode checks for a stop request this often [ticks] (0.1 s at 300 Hz)."""


@dataclass(frozen=True)
class EpisodeCondition:
    """What varies between the episodes of one trial."""

    oscillator_seed: int
    """Seed of the oscillators' random initial state."""
    ground_friction: float
    """Foot-ground friction coefficient [-]."""


@dataclass(frozen=True)
class EpisodeJob:
    """Everything a worker needs to run one episode (picklable)."""

    robot: str
    """Built-in robot name or URDF path, as for ``--robot`` (loaded in the worker)."""
    params: GaitParams
    """The gait."""
    seconds: float
    """Gait time after the stand-up [s]."""
    condition: EpisodeCondition


@dataclass(frozen=True)
class EpisodeResult:
    """What one episode measured."""

    metrics: GaitMetrics | None
    """Gait quality over the gait at full stride (None: too short a window to measure)."""
    failure: str | None
    """Why the episode failed (fell, unreachable foot target, invalid parameters, stopped),
    or None when the gait ran to the end."""
    survived: float
    """Gait time before the failure, or the whole ``seconds`` [s]."""
    wall: float
    """Wall time of the episode [s]."""
    backend: str
    """Name of the backend that ran it."""


def episode_conditions(seed: int, count: int) -> tuple[EpisodeCondition, ...]:
    """The ``count`` episode conditions of ``--seed`` ``seed`` (see the module docstring)."""
    out = []
    for k in range(count):
        sequence = np.random.SeedSequence([int(seed), k])
        osc_seed = int(sequence.generate_state(1)[0])
        u = float(np.random.default_rng(sequence).uniform(-1.0, 1.0))
        out.append(EpisodeCondition(osc_seed, DEFAULT_GROUND_FRICTION * (1 + FRICTION_SPREAD * u)))
    return tuple(out)


class _Stopped(Exception):
    pass


def _leg_failures(snapshot: RunnerSnapshot) -> str:
    sample = snapshot.sample
    if sample is None:
        return ""
    ok = (sample.reachable & sample.within_limits)[0]
    return ", ".join(LEG_NAMES[k] for k in range(len(ok)) if not ok[k])


def run_episode(
    model: RobotModel,
    backend: Backend,
    params: GaitParams,
    *,
    seconds: float,
    oscillator_seed: int,
    should_stop: Callable[[], bool] | None = None,
) -> EpisodeResult:
    """Run one episode of ``params`` on ``backend`` (reset here) and measure it.

    Args:
        model: the robot ``backend`` simulates.
        backend: a physics backend; its ground friction is the caller's to set.
        params: the gait.
        seconds: gait time after the stand-up [s].
        oscillator_seed: seed of the oscillators' random initial state.
        should_stop: polled every :data:`STOP_CHECK_TICKS` ticks; True ends the episode as
            failed ("stopped").

    Never raises for a bad gait: invalid parameters, a fall or an unreachable target are
    reported in :attr:`EpisodeResult.failure`.
    """
    clock = time.perf_counter
    start = clock()
    survived = 0.0
    failure: str | None = None
    recorder: QualityRecorder | None = None
    try:
        generator = GaitGenerator(model, params)
        runner = Runner(generator, backend, stand_up_time=STAND_UP_TIME)
        generator.reset(initial="random", seed=oscillator_seed)
        # The oscillators run while the robot stands up (at zero stride, nothing moves), as on
        # a robot whose CPG starts with the stand-up.
        for _ in range(round(STAND_UP_TIME / backend.dt)):
            generator.step()
        runner.run_for(STAND_UP_TIME)
        rate = 1.0 / backend.dt
        recorder = QualityRecorder(
            rate, seconds=seconds, has_contacts=backend.has_physics, mass=model.mass
        )
        for tick in range(round(seconds * rate)):
            if should_stop is not None and tick % STOP_CHECK_TICKS == 0 and should_stop():
                raise _Stopped
            snap = runner.step()
            recorder.add(snap)
            survived = (tick + 1) / rate
            if snap.fall is not None:
                failure = f"fell after {survived:.2f} s ({snap.fall})"
                break
            if snap.ik_failures:
                legs = _leg_failures(snap)
                failure = (
                    f"foot target unreachable or outside the joint limits after {survived:.2f} s"
                    + (f" (legs {legs})" if legs else "")
                )
                break
    except _Stopped:
        failure = "stopped"
    except GaitlabError as exc:
        failure = f"invalid gait: {exc}"
    metrics = recorder.measure() if recorder is not None else None
    return EpisodeResult(metrics, failure, survived, clock() - start, backend.name)


# -- workers ------------------------------------------------------------------------------


class BackendCache:
    """One PyBullet backend per robot, reused episode after episode (see the module notes)."""

    def __init__(self) -> None:
        self._backends: dict[str, tuple[RobotModel, Any]] = {}

    def run(
        self, job: EpisodeJob, *, should_stop: Callable[[], bool] | None = None
    ) -> EpisodeResult:
        """Run ``job`` on this cache's backend for its robot."""
        if job.robot not in self._backends:
            from gaitlab.backends.pybullet_backend import PyBulletBackend
            from gaitlab.robot.catalog import load_robot

            model = load_robot(job.robot)
            self._backends[job.robot] = (model, PyBulletBackend(model))
        model, backend = self._backends[job.robot]
        backend.set_ground_friction(job.condition.ground_friction)
        return run_episode(
            model,
            backend,
            job.params,
            seconds=job.seconds,
            oscillator_seed=job.condition.oscillator_seed,
            should_stop=should_stop,
        )

    def close(self) -> None:
        backends, self._backends = self._backends, {}
        for _, backend in backends.values():
            backend.close()


_worker_cache = BackendCache()
"""This worker process's backends (worker processes only)."""
_heap_frozen = False
"""This worker process's heap was frozen (:func:`evaluate_job`)."""
_stop_event: Any = None
"""The pool's stop event (a multiprocessing Event), set by :func:`init_local_worker`."""


def init_local_worker(stop_event: Any = None) -> None:
    """Set up a local worker process: Ctrl-C is the parent's to handle (the terminal sends it
    to the whole process group), PyBullet's banner goes nowhere, warnings about falls are not
    printed (falls are results), and ``stop_event`` ends a running episode when set."""
    global _stop_event
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)  # PyBullet prints to the C stdout on every connect
    os.close(devnull)
    _stop_event = stop_event
    quiet_logs()


def quiet_logs() -> None:
    """Falls are results here: the runner's warnings about them are not printed."""
    logging.getLogger("gaitlab").setLevel(logging.ERROR)


def _stop_requested() -> bool:
    return _stop_event is not None and _stop_event.is_set()


def evaluate_job(job: EpisodeJob) -> EpisodeResult:
    """Run ``job`` in this worker process, on its reused PyBullet backend.

    After the worker's first episode its heap (numba, PyBullet, the robot model: about 160,000
    objects) is frozen out of the garbage collector's reach (:func:`~gaitlab.realtime.freeze_heap`):
    an episode keeps every tick's snapshot until it is measured, and the full collections that
    growth triggers walked that whole heap, 65 ms each (measured: about 2 % of the episodes'
    time)."""
    global _heap_frozen
    quiet_logs()
    result = _worker_cache.run(job, should_stop=_stop_requested)
    if not _heap_frozen:
        _heap_frozen = True
        freeze_heap()
    return result
