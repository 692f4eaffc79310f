"""``report.md`` and its figures: what the tuner tried, what it found, against the start.

Figures (PNG, matplotlib; without matplotlib the report has its tables and says how to get
the figures):

- ``objective.png``: each objective over the trials, with the best so far and the starting
  preset's value; failed trials marked along the bottom.
- ``importance.png``: parameter importances (``optuna.importance``: fANOVA where scikit-learn
  is installed, else PED-ANOVA), once there are :data:`MIN_TRIALS_FOR_IMPORTANCE` complete
  trials.
- ``pareto.png`` (several objectives): the first two objectives of every complete trial, the
  Pareto front, the chosen compromise and the start.
"""

from __future__ import annotations

import collections
import importlib.util
import math
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from gaitlab.atomicfile import atomic_write_bytes, atomic_write_text
from gaitlab.tune.outputs import BEST_FILE, TRIALS_FILE
from gaitlab.tune.study import INTERRUPTED_ATTR, STUDY_FILE, TuneConfig, study_outcome
from gaitlab.tune.trial import METRIC_COLUMNS, TrialOutcome

if TYPE_CHECKING:
    from optuna.trial import FrozenTrial

__all__ = ["MIN_TRIALS_FOR_IMPORTANCE", "REPORT_FILE", "write_report"]

REPORT_FILE = "report.md"
MIN_TRIALS_FOR_IMPORTANCE = 8
"""Complete trials needed before importances mean anything."""

_METRIC_UNITS = {
    "speed_along": "m/s",
    "speed_x": "m/s",
    "speed_y": "m/s",
    "commanded_speed_x": "m/s",
    "commanded_speed_y": "m/s",
    "speed_error": "m/s",
    "speed_ratio": "",
    "yaw_rate": "rad/s",
    "yaw_rate_error": "rad/s",
    "roll_rms": "rad",
    "pitch_rms": "rad",
    "height_rms": "m",
    "foot_slip": "m/s",
    "cost_of_transport": "",
    "phase_error": "rad",
}


def _pyplot() -> Any | None:
    if importlib.util.find_spec("matplotlib") is None:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(plt: Any, fig: Any, out: Path, name: str) -> str:
    import io

    buffer = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buffer, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(out / name, buffer.getvalue())
    return name


def _fmt(value: float | None, digits: int = 4) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "not measured"
    return f"{value:.{digits}g}"


def _objective_figure(
    plt: Any, out: Path, config: TuneConfig, trials: list[Any], baseline: TrialOutcome
) -> str:
    from optuna.trial import TrialState

    n_obj = len(config.objectives)
    fig, axes = plt.subplots(n_obj, 1, figsize=(7, 2.8 * n_obj), squeeze=False)
    for i, objective in enumerate(config.objectives):
        ax = axes[i][0]
        done = [t for t in trials if t.state == TrialState.COMPLETE]
        failed = [t for t in trials if t.state == TrialState.FAIL]
        xs = [t.number for t in done]
        ys = [t.values[i] for t in done]
        ax.plot(xs, ys, "o", ms=4, color="tab:blue", label="trial")
        best_x, best_y, best = [], [], None
        for x, y in zip(xs, ys, strict=True):
            if best is None or objective.better(y, best):
                best = y
            best_x.append(x)
            best_y.append(best)
        if best_x:
            last = max(t.number for t in trials)
            ax.step(
                [*best_x, last], [*best_y, best_y[-1]], where="post", color="tab:orange",
                label="best so far",
            )  # fmt: skip
        if baseline.values is not None:
            ax.axhline(baseline.values[i], ls="--", color="gray", label="start preset")
        if failed:
            lo = min(ys) if ys else 0.0
            if baseline.values is not None:
                lo = min(lo, baseline.values[i])
            ax.plot(
                [t.number for t in failed], [lo] * len(failed), "x", color="tab:red",
                label="failed",
            )  # fmt: skip
        unit = f" [{objective.unit}]" if objective.unit else ""
        ax.set_ylabel(f"{objective.name}{unit}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    axes[-1][0].set_xlabel("trial")
    return _save(plt, fig, out, "objective.png")


def _importances(study: Any, config: TuneConfig, complete: int) -> tuple[list[Any], str]:
    """(per objective: {param: importance} or None, how they were computed or why not)."""
    if len(config.space.dimensions) < 2:
        return [], "one tuned parameter: nothing to compare"
    if complete < MIN_TRIALS_FOR_IMPORTANCE:
        return [], (
            f"{complete} complete trials: too few for importances "
            f"(at least {MIN_TRIALS_FOR_IMPORTANCE})"
        )
    import optuna

    if importlib.util.find_spec("sklearn") is not None:
        evaluator, how = optuna.importance.FanovaImportanceEvaluator(seed=config.seed), "fANOVA"
    else:
        evaluator, how = optuna.importance.PedAnovaImportanceEvaluator(), "PED-ANOVA"
    result = []
    for i, objective in enumerate(config.objectives):
        # Several objectives need a target; PED-ANOVA reads a target as "lower is better".
        sign = -1.0 if objective.direction == "maximize" else 1.0
        target = _objective_target(i, sign) if len(config.objectives) > 1 else None
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                result.append(
                    optuna.importance.get_param_importances(
                        study, evaluator=evaluator, target=target
                    )
                )
        except (ValueError, RuntimeError, ZeroDivisionError) as exc:
            return [], f"not computed ({type(exc).__name__}: {exc})"
    return result, how


def _objective_target(index: int, sign: float) -> Callable[[Any], float]:
    return lambda trial: sign * trial.values[index]


def _importance_figure(plt: Any, out: Path, config: TuneConfig, imps: list[Any]) -> str:
    fig, axes = plt.subplots(1, len(imps), figsize=(4.5 * len(imps), 2.8), squeeze=False)
    for ax, objective, imp in zip(axes[0], config.objectives, imps, strict=True):
        names = list(imp)[::-1]
        ax.barh(names, [imp[n] for n in names], color="tab:blue")
        ax.set_xlabel("importance")
        ax.set_title(objective.name)
        ax.set_xlim(0, 1)
    return _save(plt, fig, out, "importance.png")


def _pareto_figure(
    plt: Any,
    out: Path,
    config: TuneConfig,
    study: Any,
    baseline: TrialOutcome,
    best: FrozenTrial | None,
) -> str:
    from optuna.trial import TrialState

    a, b = config.objectives[0], config.objectives[1]
    done = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    front = sorted(study.best_trials, key=lambda t: t.values[0])
    fig, ax = plt.subplots(figsize=(5.5, 4.2))
    ax.plot([t.values[0] for t in done], [t.values[1] for t in done], "o", ms=4, alpha=0.5,
            label="trial")  # fmt: skip
    ax.plot([t.values[0] for t in front], [t.values[1] for t in front], "o-", color="tab:orange",
            label="Pareto front")  # fmt: skip
    if best is not None:
        ax.plot([best.values[0]], [best.values[1]], "*", ms=14, color="tab:red",
                label=f"best.json (trial {best.number})")  # fmt: skip
    if baseline.values is not None:
        ax.plot([baseline.values[0]], [baseline.values[1]], "s", color="gray", label="start")
    ax.set_xlabel(f"{a.name} [{a.unit}] ({a.direction})")
    ax.set_ylabel(f"{b.name} [{b.unit}] ({b.direction})")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    return _save(plt, fig, out, "pareto.png")


def _failure_kind(reason: str) -> str:
    text = reason.split(": ", 1)[-1]
    for key in ("fell", "unreachable", "invalid gait", "worker failed", "stopped", "not measured"):
        if key in text:
            return key
    return text[:60]


def write_report(
    out: Path,
    config: TuneConfig,
    study: Any,
    baseline: TrialOutcome,
    best: FrozenTrial | None,
) -> Path:
    """Write ``out/report.md`` and its figures."""
    from optuna.trial import TrialState

    trials = study.get_trials(deepcopy=False)
    complete = [t for t in trials if t.state == TrialState.COMPLETE]
    interrupted = [t for t in trials if t.user_attrs.get(INTERRUPTED_ATTR)]
    failed = [t for t in trials if t.state == TrialState.FAIL and t not in interrupted]
    names = ", ".join(o.name for o in config.objectives)
    lines = [
        f"# gaitlab tune: {names} on {config.robot}",
        "",
        f"Started from preset `{config.start.name}`; {len(trials)} trials: {len(complete)} "
        f"complete, {len(failed)} failed, {len(interrupted)} interrupted. Sampler "
        f"{config.sampler_name}. Each trial: {config.seeds} episode(s) of {config.seconds:g} s "
        "after a 1 s stand-up (the first 0.5 s is the stride ramp), oscillators from random "
        "states, ground friction 0.8 varied by up to 20 %, all drawn from `--seed "
        f"{config.seed}`; the score is the mean over the episodes. Target speed "
        f"{config.target_speed:g} m/s.",
        "",
        "| objective | direction | unit | definition |",
        "|---|---|---|---|",
        *(
            f"| {o.name} | {o.direction} | {o.unit or '-'} | {o.summary} |"
            for o in config.objectives
        ),
        "",
        "## Parameters",
        "",
        "| parameter | range | unit | start | best |",
        "|---|---|---|---|---|",
    ]
    best_params = config.space.apply(config.start.params, best.params) if best else None
    for d in config.space.dimensions:
        s = d.spec
        start = s.to_display(getattr(config.start.params, d.name))
        tuned = "-" if best_params is None else f"{s.to_display(getattr(best_params, d.name)):.4g}"
        lo, hi = s.to_display(d.low), s.to_display(d.high)
        lines.append(
            f"| {d.name} | {lo:.4g} .. {hi:.4g} | {s.shown_unit or '-'} | {start:.4g} | {tuned} |"
        )
    lines += ["", "Every other parameter is the start preset's.", ""]

    outcome = study_outcome(best) if best is not None else None
    title = (
        "Best gait"
        if len(config.objectives) == 1
        else "Chosen gait (compromise on the Pareto front)"
    )
    lines += [f"## {title}", ""]
    if best is None or outcome is None:
        lines += ["No trial completed: there is no best gait (and no `best.json`).", ""]
    else:
        lines += [
            f"Trial {best.number}, written to `{BEST_FILE}` (a preset: `gaitlab serve --preset "
            f"{out / BEST_FILE}`). Means over the episodes; SI units.",
            "",
            "| | start preset | best |",
            "|---|---|---|",
        ]
        for i, o in enumerate(config.objectives):
            base = _fmt(baseline.values[i]) if baseline.values else f"failed ({baseline.failure})"
            lines.append(
                f"| objective {o.name} [{o.unit or '-'}] | {base} | {_fmt(best.values[i])} |"
            )
            if outcome.worst:
                base_w = _fmt(baseline.worst[i]) if baseline.worst else "-"
                lines.append(f"| worst episode, {o.name} | {base_w} | {_fmt(outcome.worst[i])} |")
        for m in METRIC_COLUMNS:
            if m.startswith("duty_factor") or m.startswith("commanded"):
                continue
            unit = _METRIC_UNITS.get(m, "")
            label = f"{m} [{unit}]" if unit else m
            lines.append(
                f"| {label} | {_fmt(baseline.metrics.get(m))} | {_fmt(outcome.metrics.get(m))} |"
            )
        lines.append("")

    if len(config.objectives) > 1 and complete:
        front = sorted(study.best_trials, key=lambda t: t.number)
        head = " | ".join(o.name for o in config.objectives)
        lines += [
            "## Pareto front",
            "",
            f"| trial | {head} |",
            "|---|" + "---|" * len(config.objectives),
        ]
        for t in front:
            lines.append(f"| {t.number} | " + " | ".join(_fmt(v) for v in t.values) + " |")
        lines.append("")

    plt = _pyplot()
    imps, how = _importances(study, config, len(complete))
    lines += ["## Figures", ""]
    if plt is None:
        lines += ["The figures need matplotlib: `pip install 'gaitlab[experiment]'`.", ""]
    else:
        if trials:
            lines.append(
                f"![objective over trials]({_objective_figure(plt, out, config, trials, baseline)})"
            )
        if len(config.objectives) > 1 and complete:
            lines.append(
                f"![Pareto front]({_pareto_figure(plt, out, config, study, baseline, best)})"
            )
        if imps:
            lines.append(f"![parameter importances]({_importance_figure(plt, out, config, imps)})")
        lines.append("")
    lines += ["## Parameter importances", ""]
    if imps:
        lines.append(f"Computed with {how} (`optuna.importance`), normalised to sum to 1.")
        lines.append("")
        for o, imp in zip(config.objectives, imps, strict=True):
            lines.append(f"- {o.name}: " + ", ".join(f"{k} {v:.2f}" for k, v in imp.items()))
    else:
        lines.append(f"Not computed: {how}.")
    lines.append("")

    if failed:
        kinds = collections.Counter(
            _failure_kind(study_outcome(t).failure or "")
            for t in failed
            if study_outcome(t) is not None
        )
        lines += [
            "## Failed trials",
            "",
            "A trial fails when any of its episodes falls, misses a foot target (unreachable or "
            "outside the joint limits) or has invalid parameters. Reasons: "
            + ", ".join(f"{k} {n}" for k, n in kinds.most_common())
            + f". Every trial's reason is in `{TRIALS_FILE}`.",
            "",
        ]
    lines += [
        "## Files",
        "",
        f"- `{BEST_FILE}`: the best gait as a preset; `{TRIALS_FILE}`: every trial (parameters "
        "in display units, metrics, state, failure).",
        f"- `{STUDY_FILE}`: the Optuna study (`optuna-dashboard sqlite:///{STUDY_FILE}`); the "
        "same `gaitlab tune` command resumes it.",
        "",
    ]
    path = out / REPORT_FILE
    atomic_write_text(path, "\n".join(lines))
    return path
