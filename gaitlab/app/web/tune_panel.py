"""The page's Tune tab: search better gait parameters while the robot keeps walking.

The user picks an objective, the parameters to tune (with their ranges) and a budget, presses
Start, and watches the trials arrive in a table and a best-so-far plot. The search runs on the
simulator in worker processes (:class:`~gaitlab.tune.live.LiveTuning`, at most cores - 1 of
them, so the control loop keeps a core), starting from the parameters in force. "Try best"
moves the live robot to the best parameters found, smoothly (as loading a preset: the
oscillators are not reset); "Save best as preset" stores them under a name the user types.
Nothing is written to disk otherwise.

The form (objective, parameters, budget and the buttons) is each browser's own
(:class:`TuneForm`, viser's per-client GUI inside the shared tab): a browser without control
sees it disabled, except "Save best as preset", which only writes a preset and is for everyone.
The run and its display (status, plot, table, messages) are shared: every browser sees the
same run.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
import viser

from gaitlab.core.params import SPEC_BY_NAME, GaitParams, parse_number
from gaitlab.errors import GaitlabError, ParameterError
from gaitlab.robot.presets import Preset, PresetExistsError, PresetLibrary, check_preset_name
from gaitlab.tune.live import LiveTuneState, LiveTuning, TrialRow, page_workers
from gaitlab.tune.objectives import OBJECTIVES
from gaitlab.tune.request import make_config
from gaitlab.tune.space import DEFAULT_SPACE, body_height_range

if TYPE_CHECKING:
    from gaitlab.robot.model import RobotModel
    from gaitlab.tune.executors import EpisodeExecutor

__all__ = ["TuneForm", "TunePanel"]

TABLE_ROWS = 8
"""Newest trials shown in the table."""
DEFAULT_TRIALS = 30
DEFAULT_SECONDS = 4.0
DEFAULT_SEEDS = 2
MAX_TRIALS = 1000
MAX_PAGE_SEEDS = 10


def _whole(text: str, name: str, most: int) -> int:
    """A whole number typed into a box, 1..``most`` (raises ParameterError)."""
    value = parse_number(text, name)
    if value != int(value) or not 1 <= value <= most:
        raise ParameterError(f"{name}: {text.strip()} is not a whole number in 1..{most}")
    return int(value)


class TuneHost(Protocol):
    """What the panel needs of the app around it."""

    model: RobotModel
    presets: PresetLibrary

    @property
    def params(self) -> GaitParams: ...

    def load_preset(self, client_id: int | None, preset: Preset) -> None: ...

    def take_control(self, client_id: int | None) -> bool: ...


def _range_text(name: str, model: RobotModel) -> str:
    spec = SPEC_BY_NAME[name]
    low, high = body_height_range(model) if name == "body_height" else (spec.low, spec.high)
    return f"{spec.to_display(low):.4g}:{spec.to_display(high):.4g}"


class TuneForm:
    """One browser's Tune widgets (build it inside the Tune tab, with the browser's own GUI);
    its buttons call the shared :class:`TunePanel`."""

    def __init__(self, gui: viser.GuiApi, panel: TunePanel, model: RobotModel) -> None:
        self.objective = gui.add_dropdown(
            "Objective", tuple(OBJECTIVES), initial_value="speed", hint=_objective_hint()
        )
        # Text boxes read strictly at Start (viser's number box edits what is typed: 1e9 -> 19).
        self.target_speed = gui.add_text(
            "Target speed [m/s]", "0.3", hint="v* of tracking, efficiency and stability"
        )
        self.tuned: dict[str, viser.GuiCheckboxHandle] = {}
        self.ranges: dict[str, viser.GuiTextHandle] = {}
        with gui.add_folder("Parameters to tune"):
            for name in DEFAULT_SPACE:
                spec = SPEC_BY_NAME[name]
                self.tuned[name] = gui.add_checkbox(name, True, hint=spec.help)
                unit = f" [{spec.shown_unit}]" if spec.shown_unit else ""
                self.ranges[name] = gui.add_text(
                    f"{name} range{unit}", _range_text(name, model), hint="LO:HI"
                )
        with gui.add_folder("Budget"):
            self.trials = gui.add_text("Trials", str(DEFAULT_TRIALS), hint=f"1..{MAX_TRIALS}")
            self.seconds = gui.add_text(
                "Seconds per episode", f"{DEFAULT_SECONDS:g}", hint="gait time after the stand-up"
            )
            self.seeds = gui.add_text(
                "Episodes per trial", str(DEFAULT_SEEDS), hint=f"1..{MAX_PAGE_SEEDS}"
            )
        self.start_btn = gui.add_button("Start tuning", icon=viser.Icon.PLAYER_PLAY)
        self.stop_btn = gui.add_button("Stop tuning", icon=viser.Icon.PLAYER_STOP, disabled=True)
        self.try_btn = gui.add_button("Try best on the robot", disabled=True)
        self.name_txt = gui.add_text("Preset name", "tuned")
        self.save_btn = gui.add_button("Save best as preset", disabled=True)
        self.start_btn.on_click(lambda event: panel.on_start(event, self))
        self.stop_btn.on_click(lambda event: panel.on_stop(event))
        self.try_btn.on_click(lambda event: panel.on_try(event))
        self.save_btn.on_click(lambda event: panel.on_save(event, self))
        self._may_drive = True
        self._active = self._has_best = False

    def inputs(self) -> tuple[Any, ...]:
        """The widgets that make up a request."""
        return (
            self.objective,
            self.target_speed,
            *self.tuned.values(),
            *self.ranges.values(),
            self.trials,
            self.seconds,
            self.seeds,
        )

    def set_enabled(self, enabled: bool) -> None:
        """This browser may drive (start, stop, try) or only watches."""
        self._may_drive = enabled
        self._apply()

    def show_run(self, *, active: bool, has_best: bool) -> None:
        """The run's state changed: enable the buttons that apply now."""
        self._active, self._has_best = active, has_best
        self._apply()

    def _apply(self) -> None:
        drive = self._may_drive
        wanted = [(handle, not drive) for handle in self.inputs()]
        wanted += [
            (self.start_btn, not drive or self._active),
            (self.stop_btn, not drive or not self._active),
            (self.try_btn, not drive or not self._has_best),
            (self.save_btn, not self._has_best),  # saving a preset is for everyone
        ]
        for handle, disabled in wanted:
            if handle.disabled != disabled:
                handle.disabled = disabled

    def request(self, *, robot: str, model: RobotModel, params: GaitParams) -> Any:
        """The :class:`~gaitlab.tune.study.TuneConfig` of the widgets, starting from
        ``params`` (raises GaitlabError)."""
        fixed = [name for name, box in self.tuned.items() if not box.value]
        space = [
            f"{name}={self.ranges[name].value.strip()}"
            for name, box in self.tuned.items()
            if box.value
        ]
        trials = _whole(self.trials.value, "trials", MAX_TRIALS)
        seeds = _whole(self.seeds.value, "episodes per trial", MAX_PAGE_SEEDS)
        start = Preset("page", params, "the gait in force when tuning started")
        return make_config(
            robot=robot,
            model=model,
            start=start,
            objective=str(self.objective.value),
            space=space,
            fixed=fixed,
            target_speed=parse_number(self.target_speed.value, "target speed"),
            trials=trials,
            seconds=parse_number(self.seconds.value, "seconds per episode"),
            seeds=seeds,
        )


def _objective_hint() -> str:
    return "; ".join(f"{o.name}: {o.summary}" for o in OBJECTIVES.values())


class TunePanel:
    """The Tune tab's shared part (the run and its display); build it inside the tab's
    context. Each browser's form comes from :meth:`add_form`.

    Args:
        gui: where the shared widgets go (they follow every browser's form).
        host: the app (current parameters, presets, control).
        each_form: applies an action to every connected browser's form (the app keeps them).
        robot: the robot as the workers load it (built-in name or URDF path).
        make_executor: builds a run's executor from a worker count (tests pass an in-process
            one); by default local worker processes.
    """

    def __init__(
        self,
        gui: viser.GuiApi,
        host: TuneHost,
        *,
        robot: str,
        each_form: Callable[[Callable[[TuneForm], None]], None],
        make_executor: Callable[[int], EpisodeExecutor] | None = None,
    ) -> None:
        self._host = host
        self._robot = robot
        self._each_form = each_form
        self.tuning = LiveTuning(make_executor=make_executor, on_change=self.refresh)
        self._config: Any = None
        workers = page_workers()
        gui.add_markdown(
            "Searches the parameters below on the **simulator** (PyBullet), starting from the "
            f"gait in force, in {workers} worker process{'es' if workers > 1 else ''} (the "
            "robot keeps walking). Each trial walks a few episodes with random oscillator "
            "starts and ±20 % ground friction; a fall fails the trial."
        )
        # Below every browser's own form (client widgets are numbered after these otherwise).
        self.status_md = gui.add_markdown("Not started.", order=1e9)
        self.plot = gui.add_uplot(
            data=_EMPTY_PLOT,
            series=(
                {"label": "trial"},
                {"label": "trial value", "stroke": "#9aa5b1", "points": {"show": True}},
                {"label": "best so far", "stroke": "#2a7de1", "width": 2},
            ),
            scales={"x": {"time": False, "auto": True}, "y": {"auto": True}},
            title="Objective per trial, and the best so far",
            aspect=2.0,
            order=1e9 + 1,
        )
        self.table_md = gui.add_markdown("", order=1e9 + 2)
        self.result_md = gui.add_markdown("", order=1e9 + 3)

    # ------------------------------------------------------------------ forms

    def add_form(self, gui: viser.GuiApi) -> TuneForm:
        """Build a browser's form (with its own GUI, inside the tab) showing the run's state."""
        form = TuneForm(gui, self, self._host.model)
        state = self.tuning.snapshot()
        form.show_run(active=state.active, has_best=state.best_params is not None)
        return form

    # ------------------------------------------------------------------ actions

    def start(self, client_id: int | None, form: TuneForm) -> None:
        """Start a run from ``form``'s request (raises GaitlabError: nothing starts)."""
        if not self._host.take_control(client_id):
            raise GaitlabError("read-only: another browser holds control")
        config = form.request(robot=self._robot, model=self._host.model, params=self._host.params)
        self._config = config
        self.tuning.start(config)

    def on_start(self, event: viser.GuiEvent, form: TuneForm) -> None:
        try:
            self.start(event.client.client_id if event.client else None, form)
            self.result_md.content = ""
        except GaitlabError as exc:
            self.result_md.content = f"⚠ **{exc}**"

    def on_stop(self, event: viser.GuiEvent) -> None:
        if self._host.take_control(event.client.client_id if event.client else None):
            self.tuning.stop()
        else:
            self.result_md.content = "⚠ **read-only: another browser holds control**"

    def try_best(self, client_id: int | None) -> GaitParams:
        best = self.tuning.snapshot().best_params
        if best is None:
            raise GaitlabError("no complete trial yet")
        self._host.load_preset(client_id, Preset("tuned", best, "best trial of the Tune tab"))
        return best

    def on_try(self, event: viser.GuiEvent) -> None:
        try:
            self.try_best(event.client.client_id if event.client else None)
            self.result_md.content = "The robot walks with the best parameters found."
        except GaitlabError as exc:
            self.result_md.content = f"⚠ **{exc}**"

    def save_best(self, name: str) -> str:
        """Save the best parameters as preset ``name`` (never overwrites one)."""
        best = self.tuning.snapshot().best_params
        if best is None:
            raise GaitlabError("no complete trial yet")
        check_preset_name(name)
        objective = self._config.objectives[0].name if self._config else "?"
        preset = Preset(name, best, f"tuned in the page for {objective} ({self._host.model.name})")
        try:
            self._host.presets.save(preset)
        except PresetExistsError:
            raise GaitlabError(f"a preset named {name!r} exists: choose another name") from None
        return name

    def on_save(self, event: viser.GuiEvent, form: TuneForm) -> None:
        try:
            name = self.save_best(str(form.name_txt.value).strip())
            self.result_md.content = f"Saved **{name}** to `{self._host.presets.user_dir}`."
        except GaitlabError as exc:
            self.result_md.content = f"⚠ **{exc}**"

    # ------------------------------------------------------------------ display

    def refresh(self) -> None:
        """Show the run's state (called by the run after each change, from its thread)."""
        state = self.tuning.snapshot()
        has_best = state.best_params is not None
        self._each_form(lambda form: form.show_run(active=state.active, has_best=has_best))
        self.status_md.content = self._status_line(state)
        objective = self._config.objectives[0] if self._config else None
        self.plot.data = _plot_data(state.rows, objective)
        self.table_md.content = _table(state, objective)

    def _status_line(self, state: LiveTuneState) -> str:
        icon = {"running": "⏳", "stopping": "⏳", "done": "✔", "stopped": "■", "failed": "⚠"}
        line = f"{icon.get(state.status, '')} **{state.status}**: {state.message}"
        if self._config is not None and state.baseline is not None:
            o = self._config.objectives[0]
            line += f" · starting gait: {o.name} {o.format(state.baseline[0])}"
        return line


_EMPTY_PLOT = (np.array([0.0, 1.0]), np.zeros(2), np.zeros(2))
"""What the plot shows before the first trial (uPlot needs an x range)."""


def _plot_data(rows: tuple[TrialRow, ...], objective: Any) -> tuple[np.ndarray, ...]:
    """(trial numbers, trial values with NaN for failures, best so far)."""
    if not rows:
        return _EMPTY_PLOT
    x = np.array([r.number for r in rows], dtype=float)
    y = np.array([r.values[0] if r.values else math.nan for r in rows], dtype=float)
    best = np.full_like(y, np.nan)
    current = math.nan
    for i, v in enumerate(y):
        if not math.isnan(v) and (math.isnan(current) or objective.better(v, current)):
            current = v
        best[i] = current
    return (x, y, best)


def _table(state: LiveTuneState, objective: Any) -> str:
    if not state.rows:
        return ""
    names = list(state.rows[-1].params)
    head = "| # | " + (objective.name if objective else "value") + " | speed | "
    head += " | ".join(names) + " | |"
    lines = [head, "|" + "---|" * (len(names) + 4)]
    best_number = state.best.number if state.best else None
    for row in reversed(state.rows[-TABLE_ROWS:]):
        value = objective.format(row.values[0]) if row.values and objective else "failed"
        speed = f"{row.speed:.3f}" if row.speed is not None else "–"
        cells = [f"{SPEC_BY_NAME[n].to_display(row.params.get(n, math.nan)):.4g}" for n in names]
        mark = "**best**" if row.number == best_number else (row.reason[:40] or "")
        lines.append(f"| {row.number} | {value} | {speed} | " + " | ".join(cells) + f" | {mark} |")
    return "\n".join(lines)
