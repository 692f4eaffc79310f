"""The runner: owns the control loop that steps the gait generator and a backend.

* Parameters arrive as new immutable snapshots: :meth:`Runner.set_params` validates and
  precomputes in the caller's thread (raising on bad input, changing nothing) and leaves the
  result in a one-slot mailbox; the control loop swaps it in at the start of the next tick. A
  change is never half-applied and never queued behind older ones.
* Commands (pause, resume, reset) go through a queue and are executed between ticks.
* Every tick publishes its values by replacing one reference (a tuple: building the
  :class:`RunnerSnapshot` itself cost the loop 2-3 us a tick, at 300 Hz, for observers that look
  at one tick in ten): observers (the web UI) read :attr:`Runner.latest` whenever they like, get
  the snapshot of the newest tick (built on the first read) and never block the loop.
* It runs as fast as possible (:meth:`run_for`, for experiments and tests) or locked to the wall
  clock in a thread (:meth:`start`, :mod:`gaitlab.app.realtime_loop`), sleeping to monotonic
  deadlines. A tick that ends after its deadline is an overrun: counted and reported, never
  hidden.
* Before walking, the robot stands up gently: the backend is reset in a crouch with the feet on
  the ground, and the body is raised to the requested height along a smoothstep (no drop, no
  jump). The stride then grows from zero to full over :data:`GAIT_RAMP_TIME` (the gait's first
  foot targets are up to S_L/2 away from the standing pose: starting at full stride would kick
  the robot), and a pause shrinks it back to a standing pose before the gait freezes. Falls
  (large roll or pitch, body too low, body on the ground) stop the gait.
* A leg whose IK target is unreachable or outside its joint limits keeps its last good target
  (no garbage reaches the backend) and the failure is counted and shown.
* Optional feedback, not in the paper (:mod:`gaitlab.app.runner_feedback`): with non-zero
  posture or heading gains, every running tick feeds the newest measured attitude to the
  posture and heading feedback and hands its foot correction to the generator. With every gain
  0 (the default) the loop is the paper's open loop, bit for bit, and costs one flag test per
  tick.
* What a tick publishes: :mod:`gaitlab.app.snapshot`.
"""

from __future__ import annotations

import collections
import logging
import math
import queue
import threading
import time
from collections.abc import Callable
from typing import Any, assert_never

import numpy as np

from gaitlab.app.modes import TRANSITIONS, Command, CommandMethods, RunMode, refusal
from gaitlab.app.realtime_loop import RealTimeLoop
from gaitlab.app.runner_feedback import RunnerFeedback
from gaitlab.app.snapshot import RECORD_STATE, RunnerSnapshot, snapshot_of
from gaitlab.backends.base import Backend, RobotState
from gaitlab.core.feedback import (
    BalanceFeedback,
    FeedbackOutput,
)
from gaitlab.core.params import GaitParams
from gaitlab.errors import GaitlabError
from gaitlab.robot.generator import GaitGenerator, GaitSample, PreparedParams

__all__ = [
    "FALL_MAX_TILT",
    "FALL_MIN_HEIGHT_FRACTION",
    "Command",
    "RunMode",
    "Runner",
    "RunnerSnapshot",
]

log = logging.getLogger(__name__)

STAND_UP_TIME = 1.0
"""Duration of the stand-up [s]."""
CROUCH_FRACTION = 0.7
"""The stand-up starts at this fraction of the requested body height."""
GAIT_RAMP_TIME = 0.5
"""The stride grows from nothing to full (and shrinks back on pause) over this time [s]."""
FALL_MAX_TILT = math.radians(60.0)
"""A body z axis tilted from the vertical by more than this [rad] (roll, pitch or both) is a
fall."""
_COS_MAX_TILT = math.cos(FALL_MAX_TILT)
FALL_MIN_HEIGHT_FRACTION = 0.4
"""A body origin lower than this fraction of the body height is a fall."""
HISTORY_TICKS = 1200
"""Ticks of phase and contact history kept for observers (4 s at 300 Hz)."""
MAX_JOG = 0.3
"""Largest calibration jog of a joint [rad]."""
JOG_SPEED = 0.5
"""Speed at which a calibration jog is applied and removed [rad/s]."""
MIN_SPEED, MAX_SPEED = 0.05, 4.0
"""Allowed real-time speed factors (simulated seconds per wall second)."""


class Runner(RealTimeLoop, RunnerFeedback, CommandMethods):
    """Steps a :class:`GaitGenerator` (one robot) and a :class:`Backend` at the backend's rate.

    Args:
        generator: the gait generator (its ``dt`` is replaced by the backend's).
        backend: executes the joint targets.
        stand_up_time: duration of the stand-up [s]; 0 starts in the neutral stance.
        on_tick: optional callback with each snapshot, called in the control thread (keep it
            short: experiments record with it).
    """

    def __init__(
        self,
        generator: GaitGenerator,
        backend: Backend,
        *,
        stand_up_time: float = STAND_UP_TIME,
        on_tick: Callable[[RunnerSnapshot], None] | None = None,
    ) -> None:
        if generator.num_robots != 1:
            raise GaitlabError("the runner drives one robot: use a generator with num_robots=1")
        self.generator = generator
        self.backend = backend
        self.generator.dt = backend.dt
        self.stand_up_time = float(stand_up_time)
        self.on_tick = on_tick
        self._pending: PreparedParams | None = None
        self._pending_lock = threading.Lock()
        self._commands: queue.SimpleQueue[tuple[Command, object]] = queue.SimpleQueue()
        self._jog_target = np.zeros((4, 3))
        self._jog_applied = np.zeros((4, 3))
        self._held = np.zeros((4, 3))
        self._resume_pending = False
        self._held_mid_stride = False
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._record: tuple[Any, ...] | None = None
        """The newest tick's values (:data:`~gaitlab.app.snapshot.RECORD_FIELDS`), replaced every
        tick."""
        self._built: tuple[tuple[Any, ...], RunnerSnapshot] | None = None
        """A record and the snapshot built from it (:attr:`latest`)."""
        self._speed = 1.0
        self._jitter_p99 = 0.0
        self._history: collections.deque[tuple[float, np.ndarray]] = collections.deque(
            maxlen=HISTORY_TICKS
        )
        self._pending_since: float | None = None
        self._command_error: str | None = None
        self.last_param_latency: float | None = None
        """Wall time [s] from the last :meth:`set_params` to the tick that first used it."""
        self._balance = BalanceFeedback(backend.dt)
        self._feedback: FeedbackOutput | None = None
        self._feedback_on = False
        self._reset_now()
        self._check_feedback(self.generator.prepared.params[0])

    # -- inputs (any thread) ----------------------------------------------------------------

    @property
    def params(self) -> GaitParams:
        """The parameters the loop will use on its next tick."""
        pending = self._pending
        return (pending or self.generator.prepared).params[0]

    def set_params(self, params: GaitParams, *, sent_at: float | None = None) -> None:
        """Validate and queue a new parameter snapshot; used from the next tick on.

        ``sent_at`` (``time.perf_counter()``, a clock shared by the processes of this machine)
        is when the UI sent them: :attr:`last_param_latency` then covers the process boundary.

        Raises:
            ParameterError, RobotModelError: the running gait is untouched. Also feedback gains
                for a backend that measures no body orientation.
        """
        prepared = self.generator.prepare(params)
        self._check_feedback(prepared.params[0])
        with self._pending_lock:
            self._pending = prepared
            self._pending_since = time.perf_counter() if sent_at is None else sent_at

    def submit(self, command: Command, arg: object = None) -> None:
        """Queue ``command`` for the control thread (executed before the next tick). A command
        the current mode does not allow (:func:`gaitlab.app.modes.refusal`) changes nothing;
        its reason is shown in :attr:`RunnerSnapshot.error`.

        Raises:
            GaitlabError: an argument that can never be valid (checked here, in the caller's
                thread): jog offsets of the wrong shape, non-finite or too large.
        """
        if not isinstance(command, Command):
            raise GaitlabError(f"unknown command {command!r}")
        if command is Command.SET_JOG:
            arg = _checked_jog(arg)
        self._commands.put((command, arg))

    @property
    def latest(self) -> RunnerSnapshot | None:
        """The newest snapshot (never blocks): the values of one tick, the newest when read.

        Built from that tick's record on the first read and kept while no newer tick is
        published (two threads reading at once may each build one: equal snapshots)."""
        record = self._record
        if record is None:
            return None
        built = self._built
        if built is not None and built[0] is record:
            return built[1]
        snap = snapshot_of(record)
        self._built = (record, snap)
        return snap

    def _last_state(self) -> RobotState | None:
        """What the backend measured in the newest tick."""
        record = self._record
        return None if record is None else record[RECORD_STATE]

    @property
    def speed(self) -> float:
        """Real-time speed factor: simulated seconds per wall second (1 = real time)."""
        return self._speed

    def set_speed(self, factor: float) -> None:
        """Run the real-time loop faster or slower than the wall clock (simulators only).

        Raises:
            GaitlabError: for a factor outside [0.05, 4], or a backend that is not simulated.
        """
        if not (MIN_SPEED <= factor <= MAX_SPEED):
            raise GaitlabError(f"speed: {factor} outside [{MIN_SPEED}, {MAX_SPEED}]")
        if factor != 1.0 and not self.backend.teleports:
            raise GaitlabError("speed: real hardware runs in real time only")
        self._speed = float(factor)

    def history(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Recent ticks: times (T,), phases (T, 4), stance flags (T, 4) (phase < 0).

        Safe to call from any thread; only ticks in which the gait ran are included.
        """
        for _ in range(5):
            try:
                rows = list(self._history)
                break
            except RuntimeError:  # appended to while copying: try again
                continue
        else:
            rows = []
        if not rows:
            return np.zeros(0), np.zeros((0, 4)), np.zeros((0, 4), dtype=bool)
        t = np.array([r[0] for r in rows])
        phase = np.array([r[1][0] for r in rows])
        return t, phase, phase < 0.0

    # -- the loop ---------------------------------------------------------------------------

    def _reset_now(self) -> None:
        self.generator.reset()
        self._apply_pending()
        params = self.generator.prepared.params[0]
        model = self.generator.model
        self._body_height = params.body_height
        crouch = self._body_height
        if self.stand_up_time > 0:
            crouch = CROUCH_FRACTION * self._body_height
            try:
                model.check_body_height(crouch)
            except GaitlabError:
                crouch = self._body_height
        self._crouch_height = crouch
        q0 = self._stance_pose(crouch)
        state = self.backend.reset(q0, base_height=crouch)
        self._history.clear()  # a plot after Reset shows the new run only
        self._path_length = 0.0
        self._last_xy = (float(state.base_position[0]), float(state.base_position[1]))
        if not self.backend.teleports:
            # Hardware cannot be placed: every motion starts from where the robot is.
            q0 = state.q
        self._stand_from = q0
        self._tick = 0
        self._stand_ticks = max(0, round(self.stand_up_time / self.backend.dt))
        mode = RunMode.STANDING_UP if self._stand_ticks else RunMode.RUNNING
        if self.backend.needs_arming and not self.backend.status.armed:
            mode = RunMode.DISARMED
        if hasattr(self, "_mode"):
            self._set_mode(mode)
        else:  # the first reset, in __init__
            self._mode = mode
        self._held_mid_stride = False
        self._jog_target = np.zeros((4, 3))
        self._jog_applied = np.zeros((4, 3))
        self._resume_pending = False
        self._stand_tick0 = 0
        self._q_sent = q0
        self._overruns = 0
        self._ik_failures = 0
        self._fall: str | None = None
        self._ramp = 0.0  # progress of the stride ramp, 0..1
        self._ramp_target = 1.0
        self._set_amplitude(0.0)
        self._restart_feedback()
        self._rate = 1.0 / self.backend.dt
        self._publish(None, state, error=None)

    def _stance_pose(self, height: float) -> np.ndarray:
        model = self.generator.model
        ik = model.ik.solve(model.neutral_feet(height))
        if not ik.ok.all():
            raise GaitlabError("; ".join(ik.describe_failures()))
        return ik.q

    def _apply_pending(self) -> None:
        if self._pending is None:  # most ticks; a reference read is atomic, set_params locks
            return
        with self._pending_lock:
            pending, self._pending = self._pending, None
            since, self._pending_since = self._pending_since, None
        if pending is not None:
            self.generator.apply(pending)
            self._feedback_params_changed()
            if since is not None:
                self.last_param_latency = time.perf_counter() - since

    def _handle_commands(self) -> None:
        if self._commands.empty():  # most ticks (one consumer: this thread)
            return
        while True:
            try:
                command, arg = self._commands.get_nowait()
            except queue.Empty:
                return
            why = refusal(command, self._mode, hardware=self.backend.needs_arming)
            if why is None and command is Command.RESUME and self._held_mid_stride:
                why = "resume: the robot was held mid-stride (the UI was lost): press Reset"
            if why is not None:
                self._command_error = why
                log.warning("refused: %s", why)
                continue
            try:
                self._execute(command, arg)
                self._command_error = None
            except GaitlabError as exc:
                # A command the backend refused (arm with the link down, ...) is reported, not
                # raised: the loop goes on, and the robot stays in the safe state it chose.
                self._command_error = f"{command.value}: {exc}"
                log.warning("%s", self._command_error)

    def _set_mode(self, mode: RunMode) -> None:
        """Change mode along :data:`gaitlab.app.modes.TRANSITIONS` (anything else is a bug)."""
        if mode is not self._mode and mode not in TRANSITIONS[self._mode]:
            raise GaitlabError(f"internal: mode {self._mode.value} -> {mode.value} not allowed")
        self._mode = mode

    def _execute(self, command: Command, arg: object) -> None:
        """Run one accepted command (in the control thread); exhaustive over :class:`Command`."""
        if command is Command.RESET:
            self._reset_now()
        elif command is Command.PAUSE:
            self._ramp_target = 0.0
            if self._mode is RunMode.RUNNING:
                self._set_mode(RunMode.PAUSING)
        elif command is Command.RESUME:
            self._ramp_target = 1.0
            if self._mode is RunMode.PAUSING:
                self._set_mode(RunMode.RUNNING)
            elif self._mode is RunMode.PAUSED:
                # Any calibration jog returns to zero first, then the gait continues.
                self._jog_target = np.zeros((4, 3))
                self._resume_pending = True
        elif command is Command.HOLD:
            if self._mode in (RunMode.STANDING_UP, RunMode.RUNNING, RunMode.PAUSING):
                self._held = self._q_sent
                self._held_mid_stride = self._ramp > 0.0 or self._mode is RunMode.STANDING_UP
                self._ramp = self._ramp_target = 0.0
                self._set_mode(RunMode.PAUSED)
        elif command in (Command.ESTOP, Command.DISARM):
            if command is Command.ESTOP:
                self.backend.estop()
            else:
                self.backend.disarm()
            if self.backend.needs_arming:
                self._set_mode(RunMode.DISARMED)
        elif command is Command.CLEAR_ESTOP:
            self.backend.clear_estop()
        elif command is Command.ARM:
            self._arm()
        elif command is Command.RECONNECT:
            # Returns at once: the backend connects in its own thread, and until its status
            # says the link is up, arming is refused and nothing is sent.
            self.backend.reconnect(None if arg is None else str(arg))
        elif command is Command.SET_JOG:
            assert isinstance(arg, np.ndarray)
            self._jog_target = arg
        elif command is Command.SET_CALIBRATION:
            self._set_calibration(arg)
        else:
            assert_never(command)

    def _set_calibration(self, calibration: object) -> None:
        """Use another servo calibration. While paused the held pose is rebased so that every
        servo command stays the same (nothing moves); refused where the rebased pose leaves
        the new limits (the firmware would clamp it: a jump)."""
        from gaitlab.serial.backend import SerialBackend
        from gaitlab.serial.calibration import Calibration
        from gaitlab.serial.calibration_flow import rebase_pose

        backend = self.backend
        if not isinstance(backend, SerialBackend):
            raise GaitlabError(f"the {backend.name} backend has no servo calibration")
        if not isinstance(calibration, Calibration):
            raise GaitlabError("set_calibration: expected a Calibration")
        old = backend.calibration
        held = self._held + self._jog_applied
        rebased = rebase_pose(old, calibration, held)
        backend.set_calibration(calibration)  # raises (and keeps the old one) if refused
        if self._mode is RunMode.PAUSED:
            self._held, self._q_sent = rebased, rebased
            self._jog_target = np.zeros((4, 3))
            self._jog_applied = np.zeros((4, 3))

    def _arm(self) -> None:
        """Arm, then stand up from the measured pose (no jump), stride from zero."""
        self.backend.arm()
        if not self.backend.status.armed:
            return
        last = self._last_state()
        measured = last.q if last is not None else self._q_sent
        self._stand_from = measured
        self._q_sent = measured
        self._stand_tick0 = self._tick
        self._ramp, self._ramp_target = 0.0, 1.0
        self._set_amplitude(0.0)
        self.generator.reset()
        self._restart_feedback()
        self._held_mid_stride = False
        self._set_mode(RunMode.STANDING_UP if self._stand_ticks else RunMode.RUNNING)

    def step(self) -> RunnerSnapshot:
        """Run one control tick now; its snapshot."""
        self._tick_once()
        snap = self.latest
        assert snap is not None
        return snap

    def _tick_once(self) -> None:
        """One control tick (fast mode, or called by the real-time thread), published."""
        needs_arm = self.backend.needs_arming and self._mode != RunMode.DISARMED
        if needs_arm and not self.backend.status.armed:  # e-stop, link loss, watchdog
            self._set_mode(RunMode.DISARMED)  # first: the commands below see the mode as it is
        # The common tick: no command, no new parameters, a steady stride (tested here, not
        # in three calls that return at once: calls cost more than tests after a physics step).
        if not self._commands.empty():  # one consumer: this thread
            self._handle_commands()
        if self._pending is not None:  # a reference read is atomic; set_params locks
            self._apply_pending()
        sample = None
        mode = self._mode
        if mode is RunMode.RUNNING or mode is RunMode.PAUSING:
            if self._ramp != self._ramp_target:
                self._advance_ramp()
            if self._feedback_on:
                self._update_feedback()
            sample = self.generator.step()
            q = self._safe_target(sample)
            if self._ramp == 0.0 and self._ramp_target == 0.0:
                self._set_mode(RunMode.PAUSED)
                self._held = q
        elif mode is RunMode.DISARMED:
            last = self._last_state()
            q = last.q if last is not None else self._q_sent
        elif mode is RunMode.STANDING_UP:
            q = self._stand_up_target()
        else:
            q = self._q_sent
            if mode is RunMode.PAUSED:
                q = self._paused_target()
        state = self.backend.step(q)
        if sample is not None:
            # Backend time, the status line's t: plots and the status agree. The (1, 4) phases
            # as they are: history() takes the row (an index per tick costs more).
            self._history.append((state.t, sample.phase))
        # Python floats: numpy scalars cost more than the arithmetic here.
        pose = state.base_pose_floats
        x, y = pose[0], pose[1]
        last_x, last_y = self._last_xy
        self._path_length += math.hypot(x - last_x, y - last_y)
        self._last_xy = (x, y)
        self._q_sent = q
        self._tick += 1
        if (
            self._mode is RunMode.STANDING_UP
            and self._tick - self._stand_tick0 >= self._stand_ticks
        ):
            # A pause during the stand-up takes effect now: the stride stays at zero.
            self._set_mode(RunMode.RUNNING if self._ramp_target > 0.0 else RunMode.PAUSING)
        fall = self._detect_fall(state) if self.backend.has_physics else None
        if fall and self._fall is None and self._mode is not RunMode.DISARMED:
            self._fall = fall
            self._set_mode(RunMode.FALLEN)
            log.warning("robot fell: %s", fall)
        self._publish(sample, state, error=None)

    def _paused_target(self) -> np.ndarray:
        """The held pose plus the calibration jog, which moves at most JOG_SPEED."""
        limit = JOG_SPEED * self.backend.dt
        step = np.clip(self._jog_target - self._jog_applied, -limit, limit)
        self._jog_applied = self._jog_applied + step
        if self._resume_pending and not np.any(self._jog_applied):
            self._resume_pending = False
            self._set_mode(RunMode.RUNNING)
        return self._held + self._jog_applied

    def _advance_ramp(self) -> None:
        if self._ramp == self._ramp_target:
            return  # steady: nothing to change this tick
        step = self.backend.dt / GAIT_RAMP_TIME
        if self._ramp < self._ramp_target:
            self._ramp = min(self._ramp_target, self._ramp + step)
        elif self._ramp > self._ramp_target:
            self._ramp = max(self._ramp_target, self._ramp - step)
        s = self._ramp
        self._set_amplitude(s * s * (3.0 - 2.0 * s))

    def _set_amplitude(self, amplitude: float) -> None:
        """Scale the generator's stride; the runner keeps the value for its snapshots."""
        self.generator.set_amplitude(amplitude)
        self._amplitude = amplitude

    def _stand_up_target(self) -> np.ndarray:
        s = min(1.0, (self._tick - self._stand_tick0 + 1) / self._stand_ticks)
        blend = s * s * (3.0 - 2.0 * s)  # smoothstep: zero speed at both ends
        if not self.backend.teleports:
            # Hardware: joint-space blend from the measured pose to the standing pose.
            target = self._stance_pose(self._body_height)
            return self._stand_from + (target - self._stand_from) * blend
        height = self._crouch_height + (self._body_height - self._crouch_height) * blend
        return self._stance_pose(height)

    def _safe_target(self, sample: GaitSample) -> np.ndarray:
        if not sample.failed_legs:  # the common tick: one integer, no array read
            return sample.q[0]
        ok = (sample.reachable & sample.within_limits)[0]
        self._ik_failures += 1
        return np.where(ok[:, None], sample.q[0], self._q_sent)

    def _detect_fall(self, state: RobotState) -> str | None:
        """Why the robot in ``state`` has fallen, or None."""
        _, _, height, _, x, y, _ = state.base_pose_floats
        # cos(angle between body z and world z) = 1 - 2 (x^2 + y^2). A roll or a pitch beyond
        # the limit tilts the body z axis at least that much, so this also catches both.
        if 1.0 - 2.0 * (x * x + y * y) < _COS_MAX_TILT:
            roll, pitch, _ = state.rpy
            return f"tilted: roll {math.degrees(roll):.0f} deg, pitch {math.degrees(pitch):.0f} deg"
        if height < FALL_MIN_HEIGHT_FRACTION * self._body_height:
            return f"body too low: {height:.3f} m"
        if state.body_contact:
            return "body touching the ground"
        return None

    def _publish(self, sample: GaitSample | None, state: RobotState, *, error: str | None) -> None:
        feedback = self._feedback
        feedback_error = None if feedback is None else feedback.suspended
        # Every field, in the order of RECORD_FIELDS (tests/test_runner_snapshots.py checks each
        # value): a tuple here, the snapshot when read (latest).
        self._record = (
            self._tick,  # tick
            state.t,  # t
            self._mode,  # mode
            self._params,  # params
            sample,  # sample
            self._q_sent,  # q_target
            state,  # state
            self._overruns,  # overruns
            self._rate,  # tick_rate
            self._ik_failures,  # ik_failures
            self._amplitude,  # amplitude
            self._fall,  # fall
            error or self._command_error or feedback_error,  # error
            feedback,  # feedback
            self._path_length,  # path_length
            self._jitter_p99,  # jitter_p99
        )
        if self.on_tick is not None:
            snap = self.latest
            assert snap is not None
            self.on_tick(snap)

    def run_for(self, seconds: float) -> RunnerSnapshot:
        """Run ``seconds`` of backend time as fast as possible; return the last snapshot."""
        for _ in range(max(0, round(seconds / self.backend.dt))):
            self._tick_once()
        snap = self.latest
        assert snap is not None
        return snap


def _checked_jog(offsets: object) -> np.ndarray:
    jog = np.zeros((4, 3)) if offsets is None else np.asarray(offsets, dtype=float)
    if jog.shape != (4, 3) or not np.all(np.isfinite(jog)):
        raise GaitlabError("jog: expected finite offsets of shape (4, 3)")
    if np.abs(jog).max() > MAX_JOG:
        raise GaitlabError(f"jog: offsets are limited to {MAX_JOG} rad")
    return jog.copy()
