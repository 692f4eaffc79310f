"""A tuning run in the background, for the web page's Tune tab: start, watch, stop.

:class:`LiveTuning` runs :func:`~gaitlab.tune.study.run_study` in a thread of the calling
process, with the episodes in worker processes (:class:`~gaitlab.tune.executors.LocalExecutor`):
the thread only asks and tells Optuna, so the control loop next to it keeps its rate. The study
lives in memory and nothing is written to disk; what the user keeps they save as a preset.
:meth:`LiveTuning.snapshot` is a consistent copy of the run's progress for any thread to read.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

from gaitlab.core.params import GaitParams
from gaitlab.tune.errors import TuneError
from gaitlab.tune.executors import EpisodeExecutor, LocalExecutor
from gaitlab.tune.study import TuneConfig, run_study, study_outcome

if TYPE_CHECKING:
    from optuna.trial import FrozenTrial

__all__ = ["LiveTuneState", "LiveTuning", "TrialRow", "page_workers"]

log = logging.getLogger(__name__)

MAX_ROWS = 200
"""Trials kept for the page's table (the newest)."""


def page_workers(requested: int | None = None) -> int:
    """Worker processes for a tuning run next to a live robot: at most cores - 1, at least 1."""
    limit = max(1, (os.cpu_count() or 1) - 1)
    return limit if requested is None else max(1, min(int(requested), limit))


@dataclass(frozen=True)
class TrialRow:
    """One finished trial, as the page lists it."""

    number: int
    values: tuple[float, ...] | None
    """Objective values, or None for a failed trial."""
    params: dict[str, float]
    """The tuned parameters (SI units)."""
    reason: str
    """Why it failed ("" when it completed)."""
    speed: float | None
    """Mean forward speed over the trial's episodes [m/s], when measured."""


@dataclass(frozen=True)
class LiveTuneState:
    """What the run has done so far (a copy: safe to keep)."""

    status: str
    """``idle``, ``running``, ``stopping``, ``done``, ``stopped`` or ``failed``."""
    message: str
    """One line for the user: progress, or why it failed."""
    trials_done: int
    trials_wanted: int
    rows: tuple[TrialRow, ...]
    """Finished trials, oldest first (at most :data:`MAX_ROWS`)."""
    best: TrialRow | None
    """The best complete trial so far."""
    best_params: GaitParams | None
    """The starting parameters with the best trial's values put in."""
    baseline: tuple[float, ...] | None
    """The starting parameters' objective values (None while measured, or if they failed)."""
    started: float | None
    """``time.monotonic()`` when the run started."""

    @property
    def active(self) -> bool:
        return self.status in ("running", "stopping")


_IDLE = LiveTuneState("idle", "not started", 0, 0, (), None, None, None, None)


class LiveTuning:
    """One tuning run at a time, in a background thread.

    Args:
        make_executor: builds the executor of a run (tests pass an in-process one); by default
            :class:`LocalExecutor` with :func:`page_workers` processes.
        on_change: called (from the tuning thread) after every change of :meth:`snapshot`.
    """

    def __init__(
        self,
        *,
        make_executor: Callable[[int], EpisodeExecutor] | None = None,
        on_change: Callable[[], None] | None = None,
    ) -> None:
        self._make_executor = make_executor or LocalExecutor
        self._on_change = on_change
        self._lock = threading.Lock()
        self._state = _IDLE
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._executor: EpisodeExecutor | None = None
        self._config: TuneConfig | None = None

    def snapshot(self) -> LiveTuneState:
        with self._lock:
            return self._state

    def start(self, config: TuneConfig, *, workers: int | None = None) -> None:
        """Start a run of ``config`` (a new, in-memory study).

        Raises:
            TuneError: a run is still going.
        """
        with self._lock:
            if self._thread is not None and self._thread.is_alive():
                raise TuneError("a tuning run is going: stop it first")
            self._stop.clear()
            self._config = config
            self._executor = self._make_executor(page_workers(workers))
            self._state = LiveTuneState(
                "running",
                f"measuring the starting gait ({config.seeds} episodes of {config.seconds:g} s)",
                0,
                config.trials,
                (),
                None,
                None,
                None,
                time.monotonic(),
            )
            self._thread = threading.Thread(
                target=self._run, args=(config, self._executor), name="gaitlab-tune", daemon=True
            )
            self._thread.start()
        self._changed()

    def stop(self) -> None:
        """Ask the run to end now (running episodes are cut short). Returns at once."""
        with self._lock:
            executor = self._executor
            if not self._state.active:
                return
            self._stop.set()
            self._state = replace(self._state, status="stopping", message="stopping…")
        if executor is not None:
            executor.stop()
        self._changed()

    def join(self, timeout: float | None = None) -> bool:
        """Wait for the run's thread; True if it has ended."""
        thread = self._thread
        if thread is not None:
            thread.join(timeout)
            return not thread.is_alive()
        return True

    def close(self) -> None:
        """Stop any run and wait for it (for shutdown)."""
        self.stop()
        self.join(10.0)

    # ------------------------------------------------------------------ the run's thread

    def _changed(self) -> None:
        if self._on_change is not None:
            try:
                self._on_change()
            except Exception:  # a UI refresh must not end the run
                log.exception("tune: page update failed")

    def _progress(self, config: TuneConfig, done: int, wanted: int, best: Any, failed: int) -> None:
        with self._lock:
            state = self._state
            message = f"{done}/{wanted} trials, {failed} failed"
            if best is not None:
                message += ", best " + ", ".join(
                    o.format(v) for o, v in zip(config.objectives, best.values, strict=True)
                )
            best_row = self._state.best if best is None else _row(best)
            best_params = (
                state.best_params
                if best is None
                else config.space.apply(config.start.params, best.params)
            )
            self._state = replace(
                state,
                message=message if state.status == "running" else state.message,
                trials_done=done,
                best=best_row,
                best_params=best_params,
            )

    def _after_trial(self, trial: FrozenTrial) -> None:
        with self._lock:
            rows = (*self._state.rows, _row(trial))[-MAX_ROWS:]
            self._state = replace(self._state, rows=rows)
        self._changed()

    def _run(self, config: TuneConfig, executor: EpisodeExecutor) -> None:
        status, message = "done", ""
        try:
            result = run_study(
                config,
                None,
                executor,
                progress=lambda *a: self._progress(config, *a),
                after_trial=self._after_trial,
                write_report=False,
                stop=self._stop,
            )
            baseline = result.baseline.values
            with self._lock:
                self._state = replace(self._state, baseline=baseline)
            if result.interrupted:
                status, message = "stopped", f"stopped after {result.new_trials} trials"
            else:
                status, message = "done", f"done: {result.new_trials} trials"
            if result.best is None:
                message += "; no trial completed (every one fell or failed)"
        except Exception as exc:  # reported on the page, never raised into the UI
            log.exception("tune: the run failed")
            status, message = "failed", f"the run failed: {exc}"
        finally:
            try:
                executor.close()
            except Exception:
                log.exception("tune: closing the workers failed")
            with self._lock:
                self._executor = None
                summary = self._state.message
                self._state = replace(
                    self._state,
                    status=status,
                    message=f"{message} ({summary})" if status != "failed" else message,
                )
            self._changed()


def _row(trial: FrozenTrial) -> TrialRow:
    outcome = study_outcome(trial)
    values = tuple(float(v) for v in trial.values) if trial.values is not None else None
    speed = None
    reason = ""
    if outcome is not None:
        metrics = outcome.metrics or {}
        speed_value = metrics.get("speed_along")
        speed = float(speed_value) if isinstance(speed_value, (int, float)) else None
        reason = outcome.failure or ""
    return TrialRow(trial.number, values, dict(trial.params), reason, speed)
