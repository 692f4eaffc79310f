"""Episodes as Ray tasks: the same study loop, on a Ray cluster (``--ray ADDRESS|auto``).

The study stays in this process (Optuna's ask/tell, the SQLite file, one writer); only the
episodes travel, as tasks of one CPU each running :func:`~gaitlab.tune.episode.evaluate_job`.
Ray's worker processes are reused, so each keeps its PyBullet backend like a local worker.
Every node needs gaitlab installed (``pip install "gaitlab[cluster]"``), and a ``--robot`` given
as a URDF path must exist at that path on every node (built-in robots come from
``pybullet_data``).

``--ray auto`` calls ``ray.init()``: it joins the cluster in ``RAY_ADDRESS`` or one started with
``ray start`` on this machine, else starts a local Ray instance (stopped at the end); any other
value is the cluster's address (``ray://host:10001`` or ``host:6379``).
"""

from __future__ import annotations

import importlib.util
from concurrent.futures import Future
from typing import Any

from gaitlab.tune.episode import EpisodeJob, EpisodeResult, evaluate_job
from gaitlab.tune.errors import TuneError
from gaitlab.tune.executors import EpisodeExecutor

__all__ = ["RAY_MISSING", "RayExecutor", "check_ray"]

RAY_MISSING = '--ray needs Ray: pip install "gaitlab[cluster]"'


def check_ray() -> None:
    """Raises TuneError (one line saying how to install it) if Ray cannot be imported."""
    try:
        found = importlib.util.find_spec("ray") is not None
    except (ImportError, ValueError):  # a broken or blocked install
        found = False
    if not found:
        raise TuneError(RAY_MISSING)
    try:
        import ray  # noqa: F401
    except ImportError:
        raise TuneError(RAY_MISSING) from None


class RayExecutor(EpisodeExecutor):
    """Runs episodes as Ray tasks.

    Args:
        address: "auto" (join a running cluster or start a local instance) or a cluster address.
        workers: episodes at once; default: the cluster's CPUs.

    Raises:
        TuneError: Ray is missing or cannot connect.
    """

    def __init__(self, address: str = "auto", *, workers: int | None = None) -> None:
        check_ray()
        import ray

        self._ray: Any = ray
        self._owns = not ray.is_initialized()
        try:
            if self._owns:
                ray.init(
                    address=None if address == "auto" else address,
                    include_dashboard=False,
                    log_to_driver=False,
                    configure_logging=False,
                )
        except Exception as exc:  # ConnectionError, RuntimeError, ...: one line, no traceback
            raise TuneError(f"--ray {address}: cannot connect ({exc})") from None
        cpus = int(ray.cluster_resources().get("CPU", 1))
        if workers is not None and (isinstance(workers, bool) or workers < 1):
            raise TuneError(f"--workers: must be a positive integer, got {workers!r}")
        self._workers = workers if workers is not None else max(1, cpus)
        self._task = ray.remote(num_cpus=1, max_retries=0)(evaluate_job)
        self._pending: list[Any] = []
        self.name = f"ray ({cpus} CPUs, {self._workers} at once)"

    @property
    def workers(self) -> int:
        return self._workers

    def submit(self, job: EpisodeJob) -> Future[EpisodeResult]:
        ref = self._task.remote(job)
        self._pending = [r for r in self._pending if not _done(r)] + [ref]
        return ref.future()

    def stop(self) -> None:
        for ref in self._pending:
            self._ray.cancel(ref, force=True)
        self._pending = []

    def close(self) -> None:
        if self._owns and self._ray.is_initialized():
            self._ray.shutdown()
        self._owns = False


def _done(ref: Any) -> bool:
    import ray

    ready, _ = ray.wait([ref], timeout=0)
    return bool(ready)
