"""The tuning study: Optuna's ask/tell loop in this process, episodes on an executor.

One code path for every executor: the parent asks Optuna for a batch of trials (as many as
the executor runs at once), submits every episode of the batch, waits, scores each trial from
its episodes (:func:`~gaitlab.tune.trial.score_trial`) and tells Optuna, in trial order. Only
this process writes the study, so its SQLite file (``study.db`` in the output folder, which
optuna-dashboard opens) has one writer. Because the batch is asked and told in a fixed order,
a run is deterministic for a given ``--seed`` and number of workers.

- **Resume**: the same command finds the study in ``study.db`` (the options that define it are
  stored with it and must match) and runs the trials still missing up to ``--trials``; trial
  numbers continue. The sampler's seed is derived from ``--seed`` and the number of trials
  already in the study, so a resumed run does not repeat the random start of the first one.
- **Failures**: a trial whose episodes fall or miss a foot target is told as
  ``TrialState.FAIL``, with the reason and the measured metrics in its user attributes; the run
  goes on. Optuna's samplers leave failed trials out of their models; the best trial is always
  a complete one.
- **Ctrl-C**: running episodes are stopped, the trials in flight are told as failed and marked
  interrupted (they do not count towards ``--trials``), and ``trials.csv``, ``best.json`` (the
  best trial so far) and ``report.md`` are written before the run ends.
- **Baseline**: the starting preset is evaluated once, with the same episodes as every trial,
  and stored with the study: the report compares the best gait with it.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from gaitlab.core.params import GaitParams
from gaitlab.robot.presets import Preset
from gaitlab.tune.episode import (
    EpisodeCondition,
    EpisodeJob,
    EpisodeResult,
    episode_conditions,
)
from gaitlab.tune.errors import TuneError
from gaitlab.tune.executors import EpisodeExecutor
from gaitlab.tune.objectives import Objective
from gaitlab.tune.space import TuneSpace
from gaitlab.tune.trial import TrialOutcome, score_trial

if TYPE_CHECKING:
    import optuna
    from optuna.trial import FrozenTrial

__all__ = [
    "SAMPLERS",
    "STUDY_FILE",
    "TuneConfig",
    "TuneResult",
    "check_resumable",
    "run_study",
    "study_outcome",
]

STUDY_NAME = "gaitlab-tune"
STUDY_FILE = "study.db"
CONFIG_ATTR = "gaitlab_config"
"""Study user attribute: the options that define the study (compared on resume)."""
BASELINE_ATTR = "gaitlab_baseline"
"""Study user attribute: the starting preset's :class:`TrialOutcome`."""
OUTCOME_ATTR = "gaitlab_outcome"
"""Trial user attribute: the trial's :class:`TrialOutcome`."""
INTERRUPTED_ATTR = "gaitlab_interrupted"
"""Trial user attribute: the trial was cut short (Ctrl-C, a killed run); not in the budget."""
SAMPLERS = ("tpe", "cmaes", "nsga2")
"""``--sampler`` choices; by default TPE for one objective, NSGA-II for several."""
CONFIG_VERSION = 1


@dataclass(frozen=True)
class TuneConfig:
    """A tuning request (everything but where it runs)."""

    robot: str
    """Built-in robot name or URDF path, as for ``--robot``."""
    start: Preset
    """The starting preset (with any ``--set`` applied): every untuned parameter's value."""
    objectives: tuple[Objective, ...]
    """One objective, or several (multi-objective: a Pareto front)."""
    space: TuneSpace
    """The tuned parameters and their ranges."""
    target_speed: float = 0.3
    """v* of the tracking, efficiency and stability objectives [m/s]."""
    trials: int = 100
    """Trials in the study when the run ends (counting those of earlier runs)."""
    seconds: float = 6.0
    """Gait time of an episode after the stand-up [s]."""
    seeds: int = 3
    """Episodes per trial."""
    seed: int = 0
    """Seed of the episodes and the sampler."""
    sampler: str | None = None
    """One of :data:`SAMPLERS`, or None for the default."""

    def __post_init__(self) -> None:
        if self.sampler is not None and self.sampler not in SAMPLERS:
            raise TuneError(f"--sampler: expected one of {', '.join(SAMPLERS)}")
        if self.sampler_name == "cmaes" and len(self.objectives) > 1:
            raise TuneError(
                "--sampler cmaes optimises one objective; several use nsga2 (the default) or tpe"
            )
        if isinstance(self.trials, bool) or not isinstance(self.trials, int) or self.trials < 1:
            raise TuneError(f"--trials: must be a positive integer, got {self.trials!r}")
        if isinstance(self.seeds, bool) or not isinstance(self.seeds, int) or self.seeds < 1:
            raise TuneError(f"--seeds: must be a positive integer, got {self.seeds!r}")

    @property
    def sampler_name(self) -> str:
        if self.sampler is not None:
            return self.sampler
        return "tpe" if len(self.objectives) == 1 else "nsga2"

    @property
    def conditions(self) -> tuple[EpisodeCondition, ...]:
        """The episodes every trial runs."""
        return episode_conditions(self.seed, self.seeds)

    def fingerprint(self) -> dict[str, Any]:
        """The options that define the study, JSON-ready (``--trials`` is not one of them)."""
        return {
            "version": CONFIG_VERSION,
            "robot": self.robot,
            "start": self.start.params.to_display(),
            "objectives": [o.name for o in self.objectives],
            "space": self.space.as_json(),
            "target_speed": self.target_speed,
            "seconds": self.seconds,
            "seeds": self.seeds,
            "seed": self.seed,
            "sampler": self.sampler_name,
        }


@dataclass(frozen=True)
class TuneResult:
    """What a run did."""

    study: optuna.Study
    baseline: TrialOutcome
    """The starting preset's outcome."""
    best: FrozenTrial | None
    """The best trial (several objectives: the compromise on the Pareto front), or None."""
    new_trials: int
    """Trials finished by this run."""
    loop_seconds: float
    """Wall time of this run's trial loop, the baseline left out [s]."""
    interrupted: bool
    """Ctrl-C ended the run."""


def _optuna() -> Any:
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    return optuna


@contextlib.contextmanager
def _root_logger_not_bare() -> Iterator[None]:
    """Optuna's schema migration runs alembic's env.py, which calls ``logging.config.fileConfig``
    when the root logger has no handler; that disables every logger that exists (gaitlab's
    warnings would vanish for the rest of the process). A NullHandler meanwhile prevents it."""
    root = logging.getLogger()
    guard = logging.NullHandler()
    bare = not root.handlers
    if bare:
        root.addHandler(guard)
    try:
        yield
    finally:
        if bare:
            root.removeHandler(guard)


def _storage(path: Path) -> Any:
    optuna = _optuna()
    try:
        with _root_logger_not_bare():
            return optuna.storages.RDBStorage(
                f"sqlite:///{path}", engine_kwargs={"connect_args": {"timeout": 60}}
            )
    except Exception as exc:  # sqlalchemy's errors for a file that is not a study
        raise TuneError(f"{path}: not a readable study file ({type(exc).__name__})") from None


def _existing_config(path: Path) -> tuple[dict[str, Any], int] | None:
    """The stored options and trial count of the study in ``path``, or None if it has none."""
    if not path.exists():
        return None
    optuna = _optuna()
    storage = _storage(path)
    try:
        summaries = optuna.get_all_study_summaries(storage, include_best_trial=False)
    except Exception as exc:
        raise TuneError(f"{path}: not a readable study file ({type(exc).__name__})") from None
    finally:
        storage.remove_session()
    ours = [s for s in summaries if s.study_name == STUDY_NAME]
    if not ours:
        if summaries:
            raise TuneError(f"{path}: holds no gaitlab tune study; use another --out")
        return None
    return dict(ours[0].user_attrs.get(CONFIG_ATTR) or {}), ours[0].n_trials


def check_resumable(out: Path, config: TuneConfig) -> bool:
    """Whether ``out`` holds a study of ``config`` to resume (False: none yet).

    Raises:
        TuneError: ``out`` is not a directory, or its study was made with other options (the
            first differing one is named).
    """
    if out.exists() and not out.is_dir():
        raise TuneError(f"--out {out}: not a directory")
    found = _existing_config(out / STUDY_FILE)
    if found is None:
        return False
    stored, _ = found
    mine = config.fingerprint()
    for key, value in mine.items():
        if stored.get(key) != value:
            raise TuneError(
                f"{out / STUDY_FILE} was made with other options ({key}: {stored.get(key)!r}, "
                f"now {value!r}); use another --out, or the same options to resume"
            )
    return True


def _make_sampler(config: TuneConfig, seed: int) -> Any:
    optuna = _optuna()
    name = config.sampler_name
    if name == "tpe":
        startup = min(10, max(4, config.trials // 5))
        return optuna.samplers.TPESampler(seed=seed, n_startup_trials=startup, multivariate=True)
    if name == "cmaes":
        dims = config.space.dimensions
        start = config.space.values_of(config.start.params)
        x0 = {d.name: min(max(start[d.name], d.low), d.high) for d in dims}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            return optuna.samplers.CmaEsSampler(x0=x0, seed=seed)
    if name == "nsga2":
        population = min(50, max(4, config.trials // 5))
        return optuna.samplers.NSGAIISampler(population_size=population, seed=seed)
    raise TuneError(f"--sampler: unknown sampler {name!r}")


def _run_seed(seed: int, trials_so_far: int) -> int:
    return int(np.random.SeedSequence([int(seed), int(trials_so_far), 0x5EED]).generate_state(1)[0])


def _distributions(space: TuneSpace) -> dict[str, Any]:
    optuna = _optuna()
    return {d.name: optuna.distributions.FloatDistribution(d.low, d.high) for d in space.dimensions}


def _open_study(out: Path | None, config: TuneConfig) -> tuple[Any, Any]:
    """(study, storage) of ``out``, created or loaded; in memory when ``out`` is None."""
    optuna = _optuna()
    found = None if out is None else _existing_config(out / STUDY_FILE)
    n_before = 0 if found is None else found[1]
    storage = optuna.storages.InMemoryStorage() if out is None else _storage(out / STUDY_FILE)
    study = optuna.create_study(
        storage=storage,
        study_name=STUDY_NAME,
        directions=[o.direction for o in config.objectives],
        sampler=_make_sampler(config, _run_seed(config.seed, n_before)),
        load_if_exists=True,
    )
    if found is None:
        study.set_user_attr(CONFIG_ATTR, config.fingerprint())
    return study, storage


def study_outcome(trial: FrozenTrial) -> TrialOutcome | None:
    """The outcome stored with a trial (None for one that never finished)."""
    doc = trial.user_attrs.get(OUTCOME_ATTR)
    return None if doc is None else TrialOutcome.from_json(doc)


def counted(trial: FrozenTrial) -> bool:
    """Whether a trial counts towards ``--trials`` (finished, not interrupted)."""
    from optuna.trial import TrialState

    finished = trial.state in (TrialState.COMPLETE, TrialState.FAIL)
    return finished and not trial.user_attrs.get(INTERRUPTED_ATTR, False)


def _fail_abandoned(study: Any, storage: Any) -> None:
    """Trials left running by a killed run: told as failed, marked interrupted."""
    from optuna.trial import TrialState

    study_id = storage.get_study_id_from_name(STUDY_NAME)
    for trial in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        trial_id = storage.get_trial_id_from_study_id_trial_number(study_id, trial.number)
        storage.set_trial_user_attr(trial_id, INTERRUPTED_ATTR, True)
        study.tell(trial.number, state=TrialState.FAIL, skip_if_finished=True)


def _result(future: Future[EpisodeResult]) -> EpisodeResult:
    try:
        return future.result()
    except Exception as exc:  # a worker that died, a pickling error: the episode failed
        return EpisodeResult(None, f"worker failed: {type(exc).__name__}: {exc}", 0.0, 0.0, "")


def evaluate_params(
    config: TuneConfig, executor: EpisodeExecutor, batch: Sequence[GaitParams]
) -> list[TrialOutcome]:
    """Run every episode of each parameter set of ``batch`` and score them."""
    conditions = config.conditions
    futures = [
        [executor.submit(EpisodeJob(config.robot, p, config.seconds, c)) for c in conditions]
        for p in batch
    ]
    return [
        score_trial(
            config.objectives,
            params,
            conditions,
            [_result(f) for f in row],
            target_speed=config.target_speed,
        )
        for params, row in zip(batch, futures, strict=True)
    ]


@contextlib.contextmanager
def _sigint_ignored() -> Iterator[None]:
    """A second Ctrl-C while the outputs are written would leave them half done."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


AfterTrial = Callable[["FrozenTrial"], None]
ProgressCallback = Callable[[int, int, Any, int], None]
"""(trials done, trials wanted, best trial or None, failed trials) after each trial."""


class _StopRequested(Exception):
    """``stop`` was set: end the run as Ctrl-C would."""


def run_study(
    config: TuneConfig,
    out: Path | None,
    executor: EpisodeExecutor,
    *,
    progress: ProgressCallback | None = None,
    after_trial: AfterTrial | None = None,
    write_report: bool = True,
    stop: threading.Event | None = None,
) -> TuneResult:
    """Run (or resume) the study of ``config`` in ``out`` (created if needed) on ``executor``.

    Args:
        config: the request.
        out: output folder: ``study.db``, ``best.json``, ``trials.csv``, ``report.md``, PNGs;
            None keeps the study in memory and writes nothing (the web page's Tune tab).
        executor: where episodes run (not closed here).
        progress: called after each trial.
        after_trial: called with each finished trial (tests raise KeyboardInterrupt here).
        write_report: write ``report.md`` and its figures at the end.
        stop: when set (from another thread, which should also call ``executor.stop()``), the
            run ends as after Ctrl-C: trials in flight are marked interrupted.

    Raises:
        TuneError: the folder holds a study made with other options.
    """
    from optuna.trial import TrialState

    from gaitlab.tune.outputs import pick_best, write_best, write_trials_csv

    def stopping() -> bool:
        return stop is not None and stop.is_set()

    def write_files(best: FrozenTrial | None) -> None:
        if out is None:
            return
        if best is not None:
            write_best(out, config, best)
        write_trials_csv(out, config, study)

    if out is not None:
        check_resumable(out, config)
        out.mkdir(parents=True, exist_ok=True)
    study, storage = _open_study(out, config)
    _fail_abandoned(study, storage)
    distributions = _distributions(config.space)
    interrupted = False
    new_trials = 0
    loop_start = time.perf_counter()
    best_number: int | None = None
    try:
        baseline_doc = study.user_attrs.get(BASELINE_ATTR)
        if baseline_doc is None:
            baseline = evaluate_params(config, executor, [config.start.params])[0]
            if stopping():
                raise _StopRequested
            study.set_user_attr(BASELINE_ATTR, baseline.as_json())
        else:
            baseline = TrialOutcome.from_json(baseline_doc)
        best = pick_best(study, config.objectives)
        best_number = None if best is None else best.number
        loop_start = time.perf_counter()
        while True:
            trials = study.get_trials(deepcopy=False)
            done = sum(counted(t) for t in trials)
            if done >= config.trials:
                break
            if stopping():
                raise _StopRequested
            n = min(executor.workers, config.trials - done)
            asked: list[Any] = []
            for _ in range(n):
                asked.append(study.ask(distributions))
            batch = [config.space.apply(config.start.params, t.params) for t in asked]
            outcomes = evaluate_params(config, executor, batch)
            if stopping():  # the episodes were cut short: not results
                raise _StopRequested
            for told, (trial, outcome) in enumerate(zip(asked, outcomes, strict=True), 1):
                trial.set_user_attr(OUTCOME_ATTR, outcome.as_json())
                if outcome.values is None:
                    frozen = study.tell(trial, state=TrialState.FAIL)
                else:
                    frozen = study.tell(trial, list(outcome.values))
                new_trials += 1
                best = pick_best(study, config.objectives)
                if best is not None and best.number != best_number:
                    best_number = best.number
                    if out is not None:
                        write_best(out, config, best)
                if progress is not None:
                    failed = sum(
                        t.state == TrialState.FAIL and counted(t)
                        for t in study.get_trials(deepcopy=False)
                    )
                    progress(done + told, config.trials, best, failed)
                if after_trial is not None:
                    after_trial(frozen)
            if out is not None:
                write_trials_csv(out, config, study)
    except (KeyboardInterrupt, _StopRequested):
        interrupted = True
        executor.stop()
    finally:
        loop_seconds = time.perf_counter() - loop_start
        with _sigint_ignored():
            # Every trial still running was cut short: asked but not told, or asked just as
            # Ctrl-C came. One told just before Ctrl-C is finished and its result is whole: it
            # stays as it is.
            _fail_abandoned(study, storage)
            best = pick_best(study, config.objectives)
            write_files(best)
            baseline_doc = study.user_attrs.get(BASELINE_ATTR)
            baseline = TrialOutcome.from_json(baseline_doc) if baseline_doc else None
            if write_report and out is not None and baseline is not None:
                from gaitlab.tune.report import write_report as write_md

                write_md(out, config, study, baseline, best)
    if baseline is None:  # Ctrl-C before the baseline finished
        baseline = TrialOutcome(None, None, {}, "interrupted")
    return TuneResult(study, baseline, best, new_trials, loop_seconds, interrupted)
