"""The parameter widgets, built from the one parameter table (:data:`PARAM_SPECS`).

Every continuous parameter gets a slider (for dragging, over the robot's range where
:mod:`gaitlab.app.web.ranges` gives one) and a **strict** text box below it. The CPG internals
go in an "Advanced" folder, the feedback gains in their own folder.

Why a text box and not viser's number box: viser 1.1's number inputs (``add_number`` and the
box beside every slider) are Mantine ``NumberInput`` elements, which filter keystrokes as they
are typed: ``1e9`` arrives at the server as 19, ``0.1.2`` as 0.12, ``-1e9`` as -19, and ``abc``
leaves the box empty while the old value stays in force. The browser also sends every
intermediate value (typing 0.35 sends 0, 0.3, 0.35). Nothing on the server can tell those from
a real entry, so the page hides the slider's box (:data:`HIDE_SLIDER_BOXES`) and uses a text
box inside a viser form instead: keystrokes only edit the text, Enter submits it, and the server
reads it with :func:`~gaitlab.core.params.parse_number` (exactly one number, or refused with the
reason). Either way the box then shows the value in force.

Threading: viser runs callbacks on a thread pool. The panel's callbacks only forward
``(name, widget value, client id)`` to the app; setting a widget from Python (to show
parameters that changed elsewhere) fires ``on_update`` with no client, which is ignored.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import viser

from gaitlab.core.gaits import GAIT_LABELS, GAIT_PATTERNS
from gaitlab.core.params import (
    GAIT_NAMES,
    PARAM_SPECS,
    SPEC_BY_NAME,
    GaitParams,
    ParamSpec,
    parse_number,
)
from gaitlab.errors import ParameterError

__all__ = [
    "CYCLE_FREQUENCY",
    "GAIT_OPTIONS",
    "HIDE_SLIDER_BOXES",
    "TURN_OPTIONS",
    "ParamPanel",
    "Typed",
    "format_value",
]

GAIT_OPTIONS: dict[str, str] = {
    GAIT_LABELS[name] if name in ("gallop", "custom") else name: name for name in GAIT_NAMES
}
"""Dropdown label -> gait name; the paper's "gallop" is labelled as the bound it is."""

TURN_OPTIONS: dict[str, int] = {"left (+1)": 1, "straight (0)": 0, "right (-1)": -1}
"""Dropdown label -> turn_direction d (+1 counter-clockwise seen from above)."""

CYCLE_FREQUENCY = "cycle_frequency"
"""Pseudo-parameter of the "Gait cycle [Hz]" box: it sets ``omega_sw`` (see
:func:`omega_for_frequency`)."""

HIDE_SLIDER_BOXES = (
    "<style>.mantine-Slider-root ~ .mantine-NumberInput-root { display: none; }</style>"
)
"""CSS that hides the loose number box viser draws beside every slider (see the module
docstring); each slider here has a strict text box instead."""


@dataclass(frozen=True)
class Typed:
    """Text submitted from a parameter's box (Enter), to be parsed strictly."""

    text: str


ChangeHandler = Callable[[str, Any, "int | None"], None]


def _label(spec: ParamSpec) -> str:
    return f"{spec.label} [{spec.shown_unit}]" if spec.shown_unit else spec.label


def format_value(value: float) -> str:
    """A display value as the box shows it: exactly (the shortest text that reads back as the
    same float), so pressing Enter on a box that was not edited changes nothing."""
    return repr(float(value))


def omega_for_frequency(hz: float, beta: float) -> float:
    """ω_sw [rad/s] that gives a gait cycle of ``hz``.

    One cycle is half a turn of the oscillator in stance at ω_sw plus half a turn in swing at
    β ω_sw (eq. 4), so T = π/ω_sw (1 + 1/β) and ω_sw = π (1 + 1/β) f. (Reading ω_sw as
    2π f would give 2 Hz for the Table 2 value 4π rad/s; the cycle is 2.67 Hz.)
    """
    return math.pi * (1.0 + 1.0 / beta) * hz


class ParamPanel:
    """All parameter widgets. ``on_change(name, widget_value, client_id)`` gets every user edit
    (a slider's number, a dropdown's label, or :class:`Typed` text); :meth:`changes_for` turns
    it into SI parameter changes.

    Args:
        gui: where to add the widgets.
        params: the parameters shown first.
        on_change: called (on viser's thread pool) for every user edit.
        ranges: slider range [SI] per parameter name, where it differs from the table's.
    """

    def __init__(
        self,
        gui: viser.GuiApi,
        params: GaitParams,
        on_change: ChangeHandler,
        *,
        ranges: Mapping[str, tuple[float, float]] | None = None,
    ) -> None:
        self._on_change = on_change
        self._ranges = dict(ranges or {})
        self._showing = threading.local()
        self.handles: dict[str, Any] = {}
        """Parameter name -> its slider or dropdown."""
        self.boxes: dict[str, Any] = {}
        """Parameter name (or :data:`CYCLE_FREQUENCY`) -> its strict text box."""
        self.forms: dict[str, Any] = {}
        gui.add_html(HIDE_SLIDER_BOXES)
        shown = [s for s in PARAM_SPECS if s.kind != "offsets"]
        for spec in shown:
            if not (spec.advanced or spec.feedback):
                self._add(gui, spec, params)
        self._add_box(
            gui,
            "phase_offsets",
            "Custom offsets φ [deg]",
            self._offsets_text(params),
            "Four phase offsets RF LF RH LH in degrees; Enter switches to the custom gait.",
        )
        with gui.add_folder("Feedback (not in the paper)", expand_by_default=False):
            for spec in shown:
                if spec.feedback:
                    self._add(gui, spec, params)
        with gui.add_folder("Advanced (CPG)", expand_by_default=False):
            for spec in shown:
                if spec.advanced:
                    self._add(gui, spec, params)

    # -- building -------------------------------------------------------------------------

    def slider_range(self, spec: ParamSpec) -> tuple[float, float]:
        """The slider's range in display units (the robot's, else the table's)."""
        low, high = self._ranges.get(spec.name, (spec.low, spec.high))
        return spec.to_display(low), spec.to_display(high)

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
            lo, hi = self.slider_range(spec)
            shown = spec.to_display(value)
            handle = gui.add_slider(
                _label(spec),
                min=lo,
                max=hi,
                step=spec.step or (hi - lo) / 200,
                initial_value=min(max(shown, lo), hi),
                marks=((lo, f"{lo:.3g}"), (hi, f"{hi:.3g}")),
                hint=spec.help,
            )
        self.handles[spec.name] = handle
        handle.on_update(lambda event, name=spec.name: self._forward(name, event))
        if spec.kind == "float":
            self._add_box(gui, spec.name, "", format_value(spec.to_display(value)), spec.help)
        if spec.name == "omega_sw":
            self._add_box(
                gui,
                CYCLE_FREQUENCY,
                "Gait cycle [Hz]",
                _hz(params.cycle_frequency),
                "One full stride of a leg per this many per second: f = ω_sw / (π (1 + 1/β)). "
                "Enter sets ω_sw.",
            )

    def _add_box(self, gui: viser.GuiApi, name: str, label: str, text: str, hint: str) -> None:
        """A text box inside a form of its own: Enter submits its text to :meth:`_submit`."""
        form = gui.add_form(None)
        with form:
            box = gui.add_text(label, initial_value=text, hint=f"{hint} Type, then Enter.")
        form.on_submit(lambda event, name=name: self._submit(name, event))
        self.boxes[name] = box
        self.forms[name] = form

    @staticmethod
    def _gait_label(gait: str) -> str:
        return next((k for k, v in GAIT_OPTIONS.items() if v == gait), "trot")

    @staticmethod
    def _turn_label(d: int) -> str:
        return next(k for k, v in TURN_OPTIONS.items() if v == d)

    @staticmethod
    def _offsets_text(params: GaitParams) -> str:
        spec = SPEC_BY_NAME["phase_offsets"]
        offsets = params.phase_offsets or GAIT_PATTERNS.get(params.gait, (0.0,) * 4)
        return " ".join(format_value(v) for v in spec.to_display(tuple(offsets)))

    # -- widget values -> parameter changes ---------------------------------------------------

    def set_enabled(self, enabled: bool) -> None:
        """Enable every widget (the browser may edit) or disable them (it watches)."""
        for handle in (*self.handles.values(), *self.boxes.values()):
            if handle.disabled == enabled:
                handle.disabled = not enabled

    @staticmethod
    def changes_for(name: str, value: Any, params: GaitParams) -> dict[str, Any]:
        """A widget value -> SI parameter changes on top of ``params``.

        Raises:
            ParameterError: text that is not exactly the number(s) expected, or a value outside
                the table's range; ValueError for an unknown dropdown option.
        """
        if name == "gait":
            if value not in GAIT_OPTIONS:
                raise ValueError(f"gait: unknown option {value!r}")
            gait = GAIT_OPTIONS[value]
            if gait == "custom":
                # Start from the offsets of the gait in force (Table 1), then edit them.
                offsets = params.phase_offsets or GAIT_PATTERNS[params.gait]
                return {"gait": "custom", "phase_offsets": tuple(offsets)}
            return {"gait": gait, "phase_offsets": None}
        if name == "turn_direction":
            if value not in TURN_OPTIONS:
                raise ValueError(f"turn_direction: unknown option {value!r}")
            return {"turn_direction": TURN_OPTIONS[value]}
        if name == "phase_offsets":
            offsets = SPEC_BY_NAME["phase_offsets"].parse_text(_text(value))
            return {"gait": "custom", "phase_offsets": offsets}
        if name == CYCLE_FREQUENCY:
            hz = parse_number(_text(value), "gait cycle")
            omega = SPEC_BY_NAME["omega_sw"]
            low, high = (w / omega_for_frequency(1.0, params.beta) for w in (omega.low, omega.high))
            if not low <= hz <= high:
                raise ParameterError(
                    f"gait cycle: {format_value(hz)} Hz is outside [{low:.3g}, {high:.3g}] Hz "
                    f"(ω_sw {omega.low:.3g}-{omega.high:.3g} rad/s at β = {params.beta:.3g})"
                )
            return {"omega_sw": omega_for_frequency(hz, params.beta)}
        spec = SPEC_BY_NAME[name]
        if isinstance(value, Typed):
            return {name: spec.parse_text(value.text)}
        return {name: spec.check(spec.from_display(float(value)))}

    def _forward(self, name: str, event: viser.GuiEvent) -> None:
        if event.client is None or getattr(self._showing, "active", False):
            return  # our own show(): not a user edit
        self._on_change(name, event.target.value, event.client.client_id)

    def _submit(self, name: str, event: viser.GuiEvent) -> None:
        if event.client is None:
            return
        self._on_change(name, Typed(str(self.boxes[name].value)), event.client.client_id)

    # -- showing the parameters in force ------------------------------------------------------

    def show(self, params: GaitParams) -> None:
        """Make every widget display ``params`` (does not call ``on_change``); a box that was
        typed into shows the value in force again."""
        self._showing.active = True
        try:
            for spec in PARAM_SPECS:
                value = getattr(params, spec.name)
                handle = self.handles.get(spec.name)
                if spec.name == "gait":
                    _set(handle, self._gait_label(value))
                elif spec.name == "turn_direction":
                    _set(handle, self._turn_label(value))
                elif handle is not None:
                    shown = spec.to_display(value)
                    lo, hi = self.slider_range(spec)
                    _set(handle, min(max(shown, lo), hi))
                    _set(self.boxes[spec.name], format_value(shown))
            _set(self.boxes["phase_offsets"], self._offsets_text(params))
            _set(self.boxes[CYCLE_FREQUENCY], _hz(params.cycle_frequency))
        finally:
            self._showing.active = False


def _hz(frequency: float) -> str:
    """The cycle box's text: 6 significant digits (it is derived from ω_sw and β, which the
    boxes above show exactly; Enter applies the frequency as shown)."""
    return f"{frequency:.6g}"


def _text(value: Any) -> str:
    return value.text if isinstance(value, Typed) else str(value)


def _set(handle: Any, value: Any) -> None:
    """Set a widget's value if it differs (the server's copy of a box holds what was typed)."""
    if handle.value != value:
        handle.value = value
