"""The runner's posture and heading feedback (not in the paper; :mod:`gaitlab.core.feedback`).

With non-zero posture or heading gains, every running tick feeds the newest measured attitude
(base orientation: the IMU on hardware) to a :class:`~gaitlab.core.feedback.BalanceFeedback`
and hands its foot correction to the generator; with every gain 0 the loop is the paper's open
loop, bit for bit. Gains are refused for a backend that measures no orientation.

A mixin of :class:`gaitlab.app.runner.Runner` (like the web app's tabs): the runner calls these
methods from its tick, reset and parameter changes, and owns the state they keep.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from gaitlab.core.feedback import (
    Attitude,
    FootCorrection,
    commanded_yaw_rate,
)
from gaitlab.core.params import GaitParams
from gaitlab.errors import ParameterError

if TYPE_CHECKING:
    from gaitlab.app.runner import Runner

__all__ = ["RunnerFeedback"]


class RunnerFeedback:
    """The feedback part of the runner's tick."""

    def _check_feedback(self: Runner, params: GaitParams) -> None:
        """Refuse feedback gains when the backend measures no body orientation."""
        if not (params.posture_feedback or params.heading_feedback):
            return
        last = self._last_state()
        if last is not None and not last.orientation_valid:
            gains = [
                name
                for name in ("posture_gain", "posture_rate_gain", "heading_gain")
                if getattr(params, name) > 0.0
            ]
            raise ParameterError(
                f"{', '.join(gains)}: the {self.backend.name} backend reports no body "
                "orientation (no IMU measurement), which the posture and heading feedback need; "
                "set the feedback gains to 0"
            )

    def _restart_feedback(self: Runner) -> None:
        """Feedback from scratch (reset, arm): gains ramp up again, heading reference unset."""
        self._balance.reset()
        self._feedback = None
        self.generator.set_correction(None)
        self._feedback_params_changed()

    def _feedback_params_changed(self: Runner) -> None:
        prepared = self.generator.prepared
        params = prepared.params[0]
        self._params = params  # for the snapshots: the generator's parameters change only here
        self._feedback_on = (
            params.posture_feedback or params.heading_feedback or self._balance.active
        )
        self._stance_time = math.pi / params.omega_sw
        trajectory = prepared.trajectory
        self._commanded_yaw_rate = commanded_yaw_rate(
            trajectory.stride_vectors[0], trajectory.p_idle[0], self._stance_time
        )

    def _update_feedback(self: Runner) -> None:
        """Feed the newest measurement to the feedback; hand its correction to the generator."""
        state = self._last_state()
        if state is None:
            return
        prepared = self.generator.prepared
        params = prepared.params[0]
        suspended = None
        if not state.orientation_valid:
            suspended = (
                f"feedback suspended: the {self.backend.name} backend measures no orientation"
            )
        out = self._balance.update(
            params,
            Attitude.from_measurement(state.rpy, state.base_angular_velocity),
            commanded_yaw_rate=self._commanded_yaw_rate,
            amplitude=self._amplitude,
            suspended=suspended,
        )
        if not self._balance.active:  # switched off (or suspended) and faded out
            self.generator.set_correction(None)
            self._feedback = None if suspended is None else out
            self._feedback_on = params.posture_feedback or params.heading_feedback
            return
        self._feedback = out
        self.generator.set_correction(
            FootCorrection.build(
                np.array([out.levelling]),
                np.array([out.yaw_rate]),
                p_idle=prepared.trajectory.p_idle,
                stance_time=np.array([self._stance_time]),
            )
        )
