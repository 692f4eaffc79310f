"""The Hardware tab's guided servo calibration: joint by joint, zero, direction, limits, save.

The panel builds its widgets into a viser container and talks only to a
:class:`CalibrationControl` (the app adapts the runner to it): it never sees the runner or the
backend. The math and the steps are :mod:`gaitlab.serial.calibration_flow`.

Safety: every button refuses, with the reason, unless the robot is armed and paused; every move
is a jog of one joint, at most :data:`MAX_JOG_STEP` per press and :data:`MAX_JOG` from the held
pose, and never past the joint's limits; a calibration change never moves the robot (the control
side rebases the held pose). Callbacks run on viser's thread pool: they only call the control
(which enqueues) and update this panel's own widgets, never block.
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

__all__ = ["MAX_JOG_STEP", "PENDING_TIMEOUT", "CalibrationControl", "CalibrationPanel"]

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


class CalibrationPanel:
    """The guided calibration widgets, built into the current viser container of ``gui``.

    Args:
        gui: where to build (the app opens the Hardware tab's "Calibration" folder first).
        control: the only thing the panel talks to.
        may_control: whether a browser may press buttons (the app's control lock); default:
            everyone.
        clock: monotonic time [s] (tests pass a fake one).
    """

    def __init__(
        self,
        gui: viser.GuiApi,
        control: CalibrationControl,
        *,
        may_control: Callable[[viser.ClientHandle | None], bool] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._control = control
        self._may_control = may_control or (lambda client: True)
        self._clock = clock
        self._lock = threading.Lock()
        cal = control.calibration()
        self.joints: list[Joint] = [(leg, j) for leg in range(4) for j in range(3)]
        labels = [flow.joint_label(cal, joint) for joint in self.joints]
        self._by_label = dict(zip(labels, self.joints, strict=True))
        self.steps: dict[Joint, CalibrationStep] = dict.fromkeys(self.joints, CalibrationStep.ZERO)
        """Where each joint is in the flow."""
        self._refs: dict[Joint, float] = {}
        self._limits_done: dict[Joint, set[str]] = {joint: set() for joint in self.joints}
        self._jog = np.zeros((4, 3))
        self._checked: tuple[Joint, float] | None = None
        self._pending: tuple[Calibration, float] | None = None
        self._shown: dict[int, str] = {}

        self.progress_md = gui.add_markdown("")
        self.joint = gui.add_dropdown("Joint", tuple(labels), initial_value=labels[0])
        self.instructions_md = gui.add_markdown("")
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
        self.live_md = gui.add_markdown("")
        self.message_md = gui.add_markdown(f"Save writes `{control.calibration_path()}`.")
        actions: list[tuple[viser.GuiButtonHandle, Callable[[], str]]] = [
            (self.minus_btn, lambda: self._jog_by(-1.0)),
            (self.plus_btn, lambda: self._jog_by(1.0)),
            (self.zero_btn, self._set_zero),
            (self.check_btn, self._check_direction),
            (self.right_btn, self._confirm_direction),
            (self.flip_btn, self._flip),
            (self.lower_btn, lambda: self._set_limit("lower")),
            (self.upper_btn, lambda: self._set_limit("upper")),
            (self.skip_btn, self._skip),
            (self.save_btn, self._save),
        ]
        self.buttons = tuple(button for button, _ in actions)
        """Every button (each refuses unless armed and paused)."""
        for button, action in actions:
            button.on_click(self._handler(action))
        self.joint.on_update(lambda _event: self._on_joint())
        self.refresh()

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
            disabled = self._not_ready_reason() is not None
            for button in self.buttons:
                if button.disabled != disabled:
                    button.disabled = disabled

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

    def _on_joint(self) -> None:
        with self._lock:
            self._checked = None
            self._show_texts()

    def _jog_by(self, sign: float) -> str:
        step = parse_number(str(self.step_txt.value), "jog step")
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

    def _set_zero(self) -> str:
        joint = self._joint()
        ref = parse_number(str(self.ref_txt.value), "reference angle")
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
        return self._by_label[str(self.joint.value)]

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
