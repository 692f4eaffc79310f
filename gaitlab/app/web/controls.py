"""The parameter widgets, built from the one parameter table (:data:`PARAM_SPECS`).

Every tunable parameter gets a widget with its unit, range and step from its spec; the CPG
internals go in an "Advanced" folder. Widgets show display units (degrees for ``direction``);
:meth:`ParamPanel.value_to_si` converts, through the spec, in one place.

Threading: viser runs ``on_update`` callbacks on a thread pool. The panel's callbacks only
forward ``(name, SI value, client id)`` to the app; setting a widget from Python (to show
parameters that changed elsewhere) fires ``on_update`` with no client, which is ignored.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

import viser

from gaitlab.core.gaits import GAIT_LABELS
from gaitlab.core.params import GAIT_NAMES, PARAM_SPECS, GaitParams, ParamSpec

__all__ = ["GAIT_OPTIONS", "TURN_OPTIONS", "ParamPanel"]

GAIT_OPTIONS: dict[str, str] = {
    GAIT_LABELS[name] if name == "gallop" else name: name for name in GAIT_NAMES if name != "custom"
}
"""Dropdown label -> gait name; the paper's "gallop" is labelled as the bound it is."""

TURN_OPTIONS: dict[str, int] = {"left (+1)": 1, "straight (0)": 0, "right (-1)": -1}
"""Dropdown label -> turn_direction d (+1 counter-clockwise seen from above)."""

ChangeHandler = Callable[[str, Any, "int | None"], None]


def _label(spec: ParamSpec) -> str:
    return f"{spec.label} [{spec.shown_unit}]" if spec.shown_unit else spec.label


class ParamPanel:
    """All parameter widgets. ``on_change(name, si_value, client_id)`` gets every user edit."""

    def __init__(self, gui: viser.GuiApi, params: GaitParams, on_change: ChangeHandler) -> None:
        self._on_change = on_change
        self._showing = threading.local()
        self.handles: dict[str, Any] = {}
        shown = [s for s in PARAM_SPECS if s.kind != "offsets"]
        for spec in shown:
            if not (spec.advanced or spec.feedback):
                self._add(gui, spec, params)
        with gui.add_folder("Feedback (not in the paper)", expand_by_default=False):
            for spec in shown:
                if spec.feedback:
                    self._add(gui, spec, params)
        with gui.add_folder("Advanced (CPG)", expand_by_default=False):
            for spec in shown:
                if spec.advanced:
                    self._add(gui, spec, params)

    def _add(self, gui: viser.GuiApi, spec: ParamSpec, params: GaitParams) -> None:
        value = getattr(params, spec.name)
        if spec.name == "gait":
            handle = gui.add_dropdown(
                "Gait", tuple(GAIT_OPTIONS), initial_value=self._gait_label(value), hint=spec.help
            )
        elif spec.name == "turn_direction":
            handle = gui.add_dropdown(
                "Turn direction d",
                tuple(TURN_OPTIONS),
                initial_value=self._turn_label(value),
                hint=spec.help,
            )
        else:
            lo, hi = spec.display_low, spec.display_high
            handle = gui.add_slider(
                _label(spec),
                min=lo,
                max=hi,
                step=spec.step or (hi - lo) / 200,
                initial_value=spec.to_display(value),
                marks=((lo, f"{lo:.3g}"), (hi, f"{hi:.3g}")),
                hint=spec.help,
            )
        self.handles[spec.name] = handle
        handle.on_update(lambda event, name=spec.name: self._forward(name, event))

    @staticmethod
    def _gait_label(gait: str) -> str:
        return next((k for k, v in GAIT_OPTIONS.items() if v == gait), "trot")

    @staticmethod
    def _turn_label(d: int) -> str:
        return next(k for k, v in TURN_OPTIONS.items() if v == d)

    def value_to_si(self, name: str, value: Any) -> Any:
        """A widget value -> the parameter's SI value (raises ValueError for an unknown option)."""
        if name == "gait":
            if value not in GAIT_OPTIONS:
                raise ValueError(f"gait: unknown option {value!r}")
            return GAIT_OPTIONS[value]
        if name == "turn_direction":
            if value not in TURN_OPTIONS:
                raise ValueError(f"turn_direction: unknown option {value!r}")
            return TURN_OPTIONS[value]
        return next(s for s in PARAM_SPECS if s.name == name).from_display(float(value))

    def _forward(self, name: str, event: viser.GuiEvent) -> None:
        if event.client is None or getattr(self._showing, "active", False):
            return  # our own show(): not a user edit
        self._on_change(name, event.target.value, event.client.client_id)

    def show(self, params: GaitParams) -> None:
        """Make the widgets display ``params`` (does not call ``on_change``)."""
        self._showing.active = True
        try:
            for spec in PARAM_SPECS:
                handle = self.handles.get(spec.name)
                if handle is None:
                    continue
                value = getattr(params, spec.name)
                if spec.name == "gait":
                    shown = self._gait_label(value)
                elif spec.name == "turn_direction":
                    shown = self._turn_label(value)
                else:
                    shown = spec.to_display(value)
                if handle.value != shown:
                    handle.value = shown
        finally:
            self._showing.active = False
