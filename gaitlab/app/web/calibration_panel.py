"""The Hardware tab's guided servo calibration: joint by joint, zero, direction, limits, save.

The panel builds its widgets into a viser container and talks only to a
:class:`CalibrationControl` (the app adapts the runner to it): it never sees the runner or the
backend. The math and the steps are :mod:`gaitlab.serial.calibration_flow`.

Safety: every button refuses, with the reason, unless the robot is armed and paused; every move
is a jog of one joint, at most :data:`MAX_JOG_STEP` per press and :data:`MAX_JOG` from the held
pose, and never past the joint's limits; a calibration change never moves the robot (the control
side rebases the held pose). Callbacks run on viser's thread pool: they only call the control
(which enqueues) and update this panel's own widgets, never block.

The inputs (joint, jog step, reference angle, the buttons) are each browser's own
(:class:`CalibrationForm`, viser's per-client GUI, from :meth:`CalibrationPanel.add_form`):
disabled in a browser without control. The calibration session (the joint chosen, each
joint's step, the jog) and the texts are shared: every browser sees the same session.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Protocol

import numpy as np
import viser

from gaitlab.app.runner import MAX_JOG
from gaitlab.backends.base import BackendStatus
from gaitlab.core.legs import LEG_NAMES
from gaitlab.core.params import parse_number
from gaitlab.errors import GaitlabError
from gaitlab.serial import calibration_flow as flow
from gaitlab.serial.calibration import Calibration, CalibrationError
from gaitlab.serial.calibration_flow import CalibrationStep, Joint

__all__ = [
    "MAX_JOG_STEP",
    "PENDING_TIMEOUT",
    "CalibrationControl",
    "CalibrationForm",
    "CalibrationPanel",
]

log = logging.getLogger(__name__)

MAX_JOG_STEP = 0.1
"""Largest jog per button press [rad] (5.7 deg)."""

PENDING_TIMEOUT = 3.0
"""A calibration change not in force after this long [s] is reported as not applied."""

_SYMBOL = {
    CalibrationStep.ZERO: "○",
    CalibrationStep.DIRECTION: "◔",
    CalibrationStep.LIMITS: "◑",
    CalibrationStep.DONE: "✓",
}


class CalibrationControl(Protocol):
    """What the calibration panel needs from the application (an adapter over the runner)."""

    def calibration(self) -> Calibration:
        """The calibration in force."""
        ...

    def calibration_path(self) -> Path:
        """Where Save writes (``--calibration FILE`` or the robot's default path)."""
        ...

    def status(self) -> BackendStatus:
        """Armed / link_ok / estopped."""
        ...

    def mode(self) -> str:
        """The runner mode value: "paused", "running", "disarmed", ..."""
        ...

    def q_commanded(self) -> np.ndarray:
        """(4, 3) URDF joint targets in force [rad]."""
        ...

    def set_jog(self, offsets: np.ndarray) -> None:
        """Jog offsets (4, 3) [rad] from the held pose, ``|x| <= MAX_JOG``; enqueues.

        Raises:
            GaitlabError: bad offsets.
        """
        ...

    def apply_calibration(self, cal: Calibration) -> None:
        """Use ``cal``; the held pose (jog included) is rebased so nothing moves, and the jog
        is zero afterwards. Enqueues.

        Raises:
            GaitlabError: refused (nothing changes).
        """
        ...

    def save_calibration(self, cal: Calibration) -> Path:
        """Write ``cal`` atomically to :meth:`calibration_path`; return the path written.

        Raises:
            CalibrationError: not written (the old file is intact).
        """
        ...


class CalibrationForm:
    """One browser's calibration inputs (build it with :meth:`CalibrationPanel.add_form`)."""

    def __init__(self, gui: viser.GuiApi, labels: tuple[str, ...], selected: str) -> None:
        self.joint = gui.add_dropdown("Joint", labels, initial_value=selected)
        self.step_txt = gui.add_text("Jog step [rad]", initial_value="0.02")
        self.minus_btn = gui.add_button("− jog")
        self.plus_btn = gui.add_button("+ jog")
        self.ref_txt = gui.add_text("Reference angle [rad]", initial_value="0")
        self.zero_btn = gui.add_button("Set zero here")
        self.check_btn = gui.add_button("Small move to check direction")
        self.right_btn = gui.add_button("It moved the right way")
        self.flip_btn = gui.add_button("It moved the wrong way (flip)")
        self.lower_btn = gui.add_button("Set lower limit")
        self.upper_btn = gui.add_button("Set upper limit")
        self.skip_btn = gui.add_button("Skip this step")
        self.save_btn = gui.add_button("Save calibration", color="green")
        self.buttons = (
            self.minus_btn,
            self.plus_btn,
            self.zero_btn,
            self.check_btn,
            self.right_btn,
            self.flip_btn,
            self.lower_btn,
            self.upper_btn,
            self.skip_btn,
            self.save_btn,
        )
        """Every button (each refuses unless armed and paused)."""
        self._may_drive = True
        self._not_ready = True
        self.showing = threading.local()

    def set_enabled(self, enabled: bool) -> None:
        """This browser holds control (or control is free), or it watches."""
        self._may_drive = enabled
        self._apply()

    def show_ready(self, ready: bool) -> None:
        """Whether the robot is armed and paused (the buttons work)."""
        self._not_ready = not ready
        self._apply()

    def show_joint(self, label: str) -> None:
        """Show the session's joint (without it counting as a choice of this browser)."""
        if self.joint.value != label:
            self.showing.active = True
            try:
                self.joint.value = label
            finally:
                self.showing.active = False

    def _apply(self) -> None:
        wanted = [(button, self._not_ready or not self._may_drive) for button in self.buttons]
        wanted += [(w, not self._may_drive) for w in (self.joint, self.step_txt, self.ref_txt)]
        for handle, disabled in wanted:
            if handle.disabled != disabled:
                handle.disabled = disabled


class CalibrationPanel:
    """The guided calibration: the shared session and texts, built into the current viser
    container of ``gui``; each browser's inputs come from :meth:`add_form`.

    Args:
        gui: where to build (the app opens the Hardware tab's "Calibration" folder first).
        control: the only thing the panel talks to.
        each_form: applies an action to every connected browser's inputs (the app keeps them).
        may_control: whether a browser may press buttons (the app's control lock); default:
            everyone.
        clock: monotonic time [s] (tests pass a fake one).
    """

    def __init__(
        self,
        gui: viser.GuiApi,
        control: CalibrationControl,
        *,
        each_form: Callable[[Callable[[CalibrationForm], None]], None],
        may_control: Callable[[viser.ClientHandle | None], bool] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._control = control
        self._each_form = each_form
        self._may_control = may_control or (lambda client: True)
        self._clock = clock
        self._lock = threading.Lock()
        cal = control.calibration()
        self.joints: list[Joint] = [(leg, j) for leg in range(4) for j in range(3)]
        self._labels = tuple(flow.joint_label(cal, joint) for joint in self.joints)
        self._by_label = dict(zip(self._labels, self.joints, strict=True))
        self._joint_label = self._labels[0]
        """The joint being calibrated (the holder's choice; every browser shows it)."""
        self.steps: dict[Joint, CalibrationStep] = dict.fromkeys(self.joints, CalibrationStep.ZERO)
        """Where each joint is in the flow."""
        self._refs: dict[Joint, float] = {}
        self._limits_done: dict[Joint, set[str]] = {joint: set() for joint in self.joints}
        self._jog = np.zeros((4, 3))
        self._checked: tuple[Joint, float] | None = None
        self._pending: tuple[Calibration, float] | None = None
        self._shown: dict[int, str] = {}

        self.progress_md = gui.add_markdown("")
        self.instructions_md = gui.add_markdown("")
        # Below every browser's own inputs (client widgets are numbered after these otherwise).
        self.live_md = gui.add_markdown("", order=1e9)
        self.message_md = gui.add_markdown(
            f"Save writes `{control.calibration_path()}`.", order=1e9 + 1
        )
        self.refresh()

    # -- forms ---------------------------------------------------------------------------------

    def add_form(self, gui: viser.GuiApi) -> CalibrationForm:
        """Build a browser's inputs (with its own GUI, inside the panel's container)."""
        form = CalibrationForm(gui, self._labels, self._joint_label)
        actions: list[tuple[viser.GuiButtonHandle, Callable[[], str]]] = [
            (form.minus_btn, lambda: self._jog_by(form, -1.0)),
            (form.plus_btn, lambda: self._jog_by(form, 1.0)),
            (form.zero_btn, lambda: self._set_zero(form)),
            (form.check_btn, self._check_direction),
            (form.right_btn, self._confirm_direction),
            (form.flip_btn, self._flip),
            (form.lower_btn, lambda: self._set_limit("lower")),
            (form.upper_btn, lambda: self._set_limit("upper")),
            (form.skip_btn, self._skip),
            (form.save_btn, self._save),
        ]
        for button, action in actions:
            button.on_click(self._handler(action))
        form.joint.on_update(lambda event: self._on_joint(event, form))
        with self._lock:
            form.show_ready(self._not_ready_reason() is None)
        return form

    # -- the app's side ------------------------------------------------------------------------

    def refresh(self) -> None:
        """Update the texts and the buttons' disabled state (the app calls it at its status
        rate, from its render thread)."""
        with self._lock:
            reason = self._not_ready_reason(check_pending=False)
            if reason is not None and self._jog.any():
                self._jog = np.zeros((4, 3))  # resumed or disarmed: the runner drops the jog
                self._checked = None
            pending = self._pending
            if pending is not None:
                if flow.same_calibration(self._control.calibration(), pending[0]):
                    self._pending = None
                elif self._clock() - pending[1] > PENDING_TIMEOUT:
                    self._pending = None
                    self._say("⚠ The last change was not applied (the status line says why).")
            self._show_texts()
            ready = self._not_ready_reason() is None
        self._each_form(lambda form: form.show_ready(ready))

    # -- callbacks -----------------------------------------------------------------------------

    def _handler(self, action: Callable[[], str]) -> Callable[[viser.GuiEvent], None]:
        def on_click(event: viser.GuiEvent) -> None:
            if not self._may_control(event.client):
                return
            try:
                with self._lock:
                    reason = self._not_ready_reason()
                    if reason is not None:
                        raise CalibrationError(reason)
                    message = action()
                    self._show_texts()
            except GaitlabError as exc:
                self._say(f"⚠ **Refused, nothing changed:** {exc}")
            except Exception as exc:  # a callback must never take anything down
                log.exception("calibration button failed")
                self._say(f"⚠ **Refused, nothing changed:** {type(exc).__name__}: {exc}")
            else:
                self._say(message)

        return on_click

    def _on_joint(self, event: viser.GuiEvent, form: CalibrationForm) -> None:
        if getattr(form.showing, "active", False):
            return  # the session's joint shown in this browser: not its choice
        label = str(form.joint.value)
        if event.client is not None and not self._may_control(event.client):
            form.show_joint(self._joint_label)  # a watcher's change: back to the session's
            return
        with self._lock:
            if label in self._by_label and label != self._joint_label:
                self._joint_label = label
                self._checked = None
            self._show_texts()
        chosen = self._joint_label
        self._each_form(lambda f: f.show_joint(chosen))

    def _jog_by(self, form: CalibrationForm, sign: float) -> str:
        step = parse_number(str(form.step_txt.value), "jog step")
        if not 0 < step <= MAX_JOG_STEP:
            raise CalibrationError(f"jog step: must be in (0, {MAX_JOG_STEP}] rad, got {step}")
        return self._move(sign * step, "Jogged")

    def _move(self, delta: float, verb: str) -> str:
        joint = self._joint()
        jog = flow.jog_joint(
            self._jog,
            joint,
            delta,
            calibration=self._control.calibration(),
            q_cmd=self._control.q_commanded(),
            max_jog=MAX_JOG,
        )
        self._control.set_jog(jog)
        self._jog = jog
        return f"{verb} {delta:+.3f} rad (jog {jog[joint]:+.3f} rad from the held pose)."

    def _set_zero(self, form: CalibrationForm) -> str:
        joint = self._joint()
        ref = parse_number(str(form.ref_txt.value), "reference angle")
        cal = self._control.calibration()
        new = flow.set_zero(cal, joint, self._control.q_commanded(), ref=ref)
        self._apply(cal, new)
        self._refs[joint] = ref
        self.steps[joint] = CalibrationStep.DIRECTION
        return f"Zero set: this pose now reads {ref:+.4f} rad (offset {new.offset[joint]:+.4f})."

    def _check_direction(self) -> str:
        joint = self._joint()
        cal, q = self._control.calibration(), self._control.q_commanded()
        delta = flow.direction_check_delta(cal, q, joint)
        message = self._move(delta, "Moved")
        self._checked = (joint, delta)
        way = "up" if delta > 0 else "down"
        return f"{message} Did it turn the way the ghost shows ({way} the joint axis)?"

    def _confirm_direction(self) -> str:
        joint = self._checked_joint()
        assert self._checked is not None
        self._move(-self._checked[1], "Back")
        self._checked = None
        self.steps[joint] = CalibrationStep.LIMITS
        return "Direction confirmed; moved back. Now the limits."

    def _flip(self) -> str:
        joint = self._checked_joint()
        cal = self._control.calibration()
        pivot = self._refs.get(joint, float(cal.offset[joint]))
        new = flow.flip_direction(cal, joint, pivot=pivot)
        self._apply(cal, new)
        self._checked = None
        return (
            f"Direction flipped to {int(new.direction[joint]):+d} (nothing moved; the ghost now "
            "shows where the joint really is). Press *Small move* again to confirm."
        )

    def _set_limit(self, side: str) -> str:
        joint = self._joint()
        cal = self._control.calibration()
        new = flow.set_limit(cal, joint, side, self._control.q_commanded())
        self._apply(cal, new)
        done = self._limits_done[joint]
        done.add(side)
        if done == {"lower", "upper"}:
            self.steps[joint] = CalibrationStep.DONE
        return f"{side.capitalize()} limit set to {getattr(new, side)[joint]:+.4f} rad."

    def _skip(self) -> str:
        joint = self._joint()
        self.steps[joint] = flow.NEXT_STEP[self.steps[joint]]
        self._checked = None
        return f"Skipped to: {self.steps[joint].value}."

    def _save(self) -> str:
        path = self._control.save_calibration(self._control.calibration())
        return f"✓ Saved to `{path}`."

    # -- helpers -------------------------------------------------------------------------------

    def _joint(self) -> Joint:
        return self._by_label[self._joint_label]

    def _checked_joint(self) -> Joint:
        joint = self._joint()
        if self._checked is None or self._checked[0] != joint:
            raise CalibrationError("make the small move first, then say which way it went")
        return joint

    def _apply(self, old: Calibration, new: Calibration) -> None:
        """Check the rebased pose here (a clear reason before anything is sent), then hand the
        change over; the control folds the jog into the held pose."""
        flow.rebase_pose(old, new, self._control.q_commanded())
        self._control.apply_calibration(new)
        self._pending = (new, self._clock())
        self._jog = np.zeros((4, 3))

    def _not_ready_reason(self, *, check_pending: bool = True) -> str | None:
        status, mode = self._control.status(), self._control.mode()
        if status.estopped:
            return "the e-stop is latched (clear it, arm, then pause)"
        if not status.link_ok:
            return f"the link to the robot is down ({status.message})"
        if not status.armed:
            return "arm the robot first (Safety), then pause it"
        if mode != "paused":
            return f"pause the robot first (it is {mode})"
        if check_pending and self._pending is not None:
            return "the last change is still being applied; try again in a moment"
        return None

    def _say(self, text: str) -> None:
        self.message_md.content = text

    def _show_texts(self) -> None:
        joint = self._joint()
        cal, q = self._control.calibration(), self._control.q_commanded()
        legs = []
        for leg, name in enumerate(LEG_NAMES):
            legs.append(name + " " + "".join(_SYMBOL[self.steps[(leg, j)]] for j in range(3)))
        done = sum(step is CalibrationStep.DONE for step in self.steps.values())
        self._update(self.progress_md, f"**Progress {done}/12** · " + " · ".join(legs))
        reason = self._not_ready_reason()
        ready = "" if reason is None else f"\n\n⚠ Buttons are off: {reason}."
        text = flow.STEP_INSTRUCTIONS[self.steps[joint]]
        ghost = "\n\nThe blue ghost is the commanded pose; the solid robot is the measured one."
        self._update(self.instructions_md, text + ghost + ready)
        lo, hi = float(cal.lower[joint]), float(cal.upper[joint])
        self._update(
            self.live_md,
            f"**{flow.joint_label(cal, joint)}** · commanded {q[joint]:+.4f} rad "
            f"({np.degrees(q[joint]):+.1f}°) · offset {cal.offset[joint]:+.4f} rad · "
            f"direction {int(cal.direction[joint]):+d} · limits [{lo:+.4f}, {hi:+.4f}] rad · "
            f"jog {self._jog[joint]:+.3f} rad",
        )

    def _update(self, handle: viser.GuiMarkdownHandle, content: str) -> None:
        """Send a text only when it changed (refresh runs at the status rate)."""
        key = id(handle)
        if self._shown.get(key) != content:
            self._shown[key] = content
            handle.content = content
