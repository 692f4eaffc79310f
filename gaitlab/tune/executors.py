"""Where episodes run: one small interface, local worker processes or the calling process.

The study (:mod:`gaitlab.tune.study`) asks an :class:`EpisodeExecutor` to run episodes and gets
``concurrent.futures`` futures back; it never knows where they ran. :class:`LocalExecutor` is a
process pool on this machine (each worker with its own headless PyBullet), :class:`InlineExecutor`
runs episodes in the calling process (tests, benchmarks), and
:class:`~gaitlab.tune.ray_backend.RayExecutor` sends them to a Ray cluster.
"""

from __future__ import annotations

import multiprocessing
import os
from abc import ABC, abstractmethod
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool

from gaitlab.tune.episode import (
    BackendCache,
    EpisodeJob,
    EpisodeResult,
    evaluate_job,
    init_local_worker,
)
from gaitlab.tune.errors import TuneError

__all__ = ["EpisodeExecutor", "InlineExecutor", "LocalExecutor", "default_workers"]


def default_workers() -> int:
    """One worker per core."""
    return os.cpu_count() or 1


class EpisodeExecutor(ABC):
    """Runs episodes somewhere and hands back futures."""

    name: str = "executor"
    """Short description for messages and the report ("2 local processes", "ray")."""

    @property
    @abstractmethod
    def workers(self) -> int:
        """How many episodes run at once."""

    @abstractmethod
    def submit(self, job: EpisodeJob) -> Future[EpisodeResult]:
        """Start ``job``; the future's result is its :class:`EpisodeResult`."""

    def stop(self) -> None:  # noqa: B027 - optional hook
        """Ask running episodes to end now (their results then say "stopped")."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release the workers (waits for running episodes). Idempotent."""

    def __enter__(self) -> EpisodeExecutor:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


class InlineExecutor(EpisodeExecutor):
    """Runs each episode at once in the calling process (one worker)."""

    name = "in-process"

    def __init__(self) -> None:
        self._cache = BackendCache()

    @property
    def workers(self) -> int:
        return 1

    def submit(self, job: EpisodeJob) -> Future[EpisodeResult]:
        future: Future[EpisodeResult] = Future()
        try:
            future.set_result(self._cache.run(job))
        except Exception as exc:  # the same contract as a worker process: in the future
            future.set_exception(exc)
        return future

    def close(self) -> None:
        self._cache.close()


def _context() -> multiprocessing.context.BaseContext:
    # Never "fork": the parent holds an SQLite connection and maybe threads.
    methods = multiprocessing.get_all_start_methods()
    return multiprocessing.get_context("forkserver" if "forkserver" in methods else "spawn")


class LocalExecutor(EpisodeExecutor):
    """A pool of ``workers`` processes on this machine (forkserver, else spawn).

    Each worker ignores Ctrl-C (the parent handles it and calls :meth:`stop`, which ends the
    running episodes within 0.1 s of simulated time). A worker that dies (a crash in PyBullet)
    fails the episodes it held; the next :meth:`submit` starts a new pool.

    Raises:
        TuneError: ``workers`` is not a positive integer.
    """

    def __init__(self, workers: int | None = None) -> None:
        workers = default_workers() if workers is None else workers
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise TuneError(f"--workers: must be a positive integer, got {workers!r}")
        self._workers = workers
        self._context = _context()
        self._stop = self._context.Event()
        self._pool: ProcessPoolExecutor | None = None
        self.name = f"{workers} local process{'es' if workers > 1 else ''}"

    @property
    def workers(self) -> int:
        return self._workers

    def _new_pool(self) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(
            max_workers=self._workers,
            mp_context=self._context,
            initializer=init_local_worker,
            initargs=(self._stop,),
        )

    def submit(self, job: EpisodeJob) -> Future[EpisodeResult]:
        if self._pool is None:
            self._pool = self._new_pool()
        try:
            return self._pool.submit(evaluate_job, job)
        except BrokenProcessPool:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = self._new_pool()
            return self._pool.submit(evaluate_job, job)

    def stop(self) -> None:
        self._stop.set()

    def close(self) -> None:
        pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
        self._stop.clear()
