"""The serial hardware backend: gaitlab's joint targets to a microcontroller, telemetry back.

The microcontroller is authoritative for safety (its own watchdog, limits, e-stop latch); this
adapter adds the host's half on top of :class:`~gaitlab.serial.link.SerialLink`:

* :meth:`SerialBackend.step` never touches the port. It validates the target (NaN/inf never
  reach the wire), clamps it to the calibrated joint limits and rate-limits it to the calibrated
  speed (both counted and reported in :attr:`~SerialBackend.status`, never silent), converts it
  to servo angles and leaves it in the link's one-slot mailbox. It returns the newest measured
  state (telemetry in URDF terms: a :class:`~gaitlab.backends.base.RobotState`).
* :meth:`~SerialBackend.arm` starts from the measured pose: the rate limiter is seeded from the
  telemetry, so the first targets move away from where the joints are, at most at the speed
  limit (the firmware seeds its own setpoint the same way).
* Only the constructor waits for its first connection, so that a port that cannot be opened or
  firmware that does not answer is an error there; :meth:`~SerialBackend.reconnect` returns at
  once and the robot stays disarmed until :meth:`~SerialBackend.arm`.
"""

from __future__ import annotations

import atexit
import contextlib
import math
import weakref
from dataclasses import dataclass

import numpy as np
from serial.tools import list_ports as _list_ports

from gaitlab.backends.base import Backend, BackendError, BackendStatus, RobotState
from gaitlab.errors import GaitlabError
from gaitlab.robot.model import RobotModel
from gaitlab.serial import codes as c
from gaitlab.serial import messages as m
from gaitlab.serial.calibration import Calibration, default_calibration
from gaitlab.serial.calibration_flow import rebase_pose
from gaitlab.serial.codes import ErrorCode, ProtocolError, State, code_name
from gaitlab.serial.link import BITS_PER_BYTE, SerialLink
from gaitlab.serial.session import ACK_RETRY_INTERVAL
from gaitlab.serial.units import encode_angles, rotate_body_to_world

__all__ = [
    "CLAMP_REPORTED_BEYOND",
    "DEFAULT_BAUD",
    "DEFAULT_LINK_TIMEOUT",
    "MAX_WIRE_SHARE",
    "SerialBackend",
    "auto_telemetry_rate",
    "calibration_messages",
    "list_ports",
]

DEFAULT_BAUD = 1_000_000
"""Default baud rate: 300 Hz targets use 10 % of it, 300 Hz telemetry 21 %."""

DEFAULT_LINK_TIMEOUT = 0.1
"""No telemetry for this long [s] and the link is lost."""

CALIBRATION_RETRIES = 20
"""SET_LIMITS (80 bytes on the wire) is sent up to this many times by :meth:`set_calibration`."""

ARMED_WAIT_SHARE = 0.5
"""Armed, :meth:`SerialBackend.set_calibration` waits for its two ACKs at most this share of
the firmware's hold plus limp time (no targets flow meanwhile)."""

MAX_WIRE_SHARE = 0.6
"""The automatic telemetry rate keeps telemetry plus heartbeat replies within this share of the
firmware-to-host direction (decision 9)."""

STATS_MAX_AGE = 0.1
""":attr:`SerialBackend.status` carries statistics at most this old [s]."""

HEARTBEAT_RATE = 50.0
"""Heartbeats per second [Hz]: round-trip samples, and liveness while disarmed."""

CLAMP_REPORTED_BEYOND = 1e-3
"""A target beyond a joint limit is always clamped, but counted and reported as clamped only
when it is more than this beyond [rad] (five wire counts, 0.06 deg): a joint resting at a limit
is measured up to a few counts past it (the wire's rounding both ways and the calibration's
scale), and the stand-up after arming starts from the measured pose."""


def auto_telemetry_rate(baud: float, control_rate: float = 300.0) -> int:
    """The telemetry rate [Hz] a baud rate can carry: the control rate, or the largest multiple
    of 10 Hz (at least 10 Hz) that keeps TELEMETRY plus the 50 Hz HEARTBEAT_REPLY within
    :data:`MAX_WIRE_SHARE` of the firmware-to-host direction. 1 Mbaud -> 300 Hz,
    115200 baud -> 90 Hz."""
    capacity = baud / BITS_PER_BYTE  # bytes/s
    replies = HEARTBEAT_RATE * (m.HeartbeatReply.payload_size() + m.FRAME_OVERHEAD)
    telemetry_frame = m.Telemetry.payload_size() + m.FRAME_OVERHEAD
    fits = (MAX_WIRE_SHARE * capacity - replies) / telemetry_frame
    return int(max(10, min(round(control_rate), 10 * math.floor(fits / 10))))


def list_ports() -> list[tuple[str, str]]:
    """Serial ports pyserial can see: (device, description), sorted by device."""
    return sorted((port.device, port.description) for port in _list_ports.comports())


def calibration_messages(cal: Calibration) -> tuple[m.SetLimits, m.SetRest]:
    """SET_LIMITS and SET_REST of a calibration (servo side)."""
    lo, hi = cal.servo_limits()
    limits = m.SetLimits.from_radians(lo.ravel(), hi.ravel(), cal.servo_max_speed().ravel())
    return limits, m.SetRest.from_radians(cal.urdf_to_servo(cal.rest).ravel())


@dataclass(frozen=True)
class _Measured:
    """One telemetry frame in gaitlab terms."""

    q: np.ndarray
    faults: tuple[str, ...]
    battery: float | None
    orientation: np.ndarray
    angular_velocity: np.ndarray
    imu: bool
    """The orientation and angular velocity come from a valid IMU reading."""


class SerialBackend(Backend):
    """A real robot behind a serial port (USB-UART, USB-CDC, or a pty from the emulator).

    Args:
        model: the robot.
        device: port name (``/dev/ttyUSB0``, ``COM3``, a pty path) or a pyserial URL.
        baud: baud rate (ignored by USB-CDC and ptys).
        calibration: URDF <-> servo mapping, limits and speed limits (default: from the model).
        dt: control period [s].
        link_timeout: no telemetry for this long [s] -> link lost (raised to at least 4
            telemetry periods).
        handshake_timeout: time [s] to wait for the firmware's answer and first telemetry.
        ack_timeout: time [s] :meth:`arm` waits for the firmware's acknowledgement.
        write_timeout: write timeout [s]; small and positive.
        hold_timeout: firmware watchdog: ARMED -> HOLD after this long without targets [s].
        limp_timeout: firmware watchdog: HOLD -> LIMP after this further time [s].
        telemetry_rate: telemetry rate [Hz]; by default what ``baud`` can carry.
        park_speed: joint speed [rad/s] at which the firmware parks at the rest pose; 0 removes
            torque at once.
        park_timeout: parking gives up and removes torque after this long [s].
        heartbeat_rate: heartbeats per second [Hz].
        switch_interval: :func:`sys.setswitchinterval` [s] while open; None leaves it.
        keep_sent_targets: remember the last N targets sent in :attr:`sent_targets`.

    Raises:
        BackendError: the port cannot be opened, no firmware answers, or it speaks another
            protocol version or drives another number of joints, or refuses the configuration.
    """

    name = "serial"
    has_physics = True
    teleports = False
    needs_arming = True

    def __init__(
        self,
        model: RobotModel,
        device: str,
        *,
        baud: int = DEFAULT_BAUD,
        calibration: Calibration | None = None,
        dt: float = 1.0 / 300.0,
        link_timeout: float = DEFAULT_LINK_TIMEOUT,
        handshake_timeout: float = 2.0,
        ack_timeout: float = 0.3,
        write_timeout: float = 0.02,
        hold_timeout: float = 0.1,
        limp_timeout: float = 1.0,
        telemetry_rate: float | None = None,
        park_speed: float = 0.5,
        park_timeout: float = 3.0,
        heartbeat_rate: float = HEARTBEAT_RATE,
        switch_interval: float | None = 2e-4,
        keep_sent_targets: int = 0,
    ) -> None:
        super().__init__(model, dt=dt)
        for key, value in (
            ("baud", baud),
            ("link_timeout", link_timeout),
            ("handshake_timeout", handshake_timeout),
            ("ack_timeout", ack_timeout),
            ("write_timeout", write_timeout),
            ("hold_timeout", hold_timeout),
            ("park_timeout", park_timeout),
            ("heartbeat_rate", heartbeat_rate),
        ):
            if not (math.isfinite(value) and value > 0):
                raise BackendError(f"{key}: must be positive, got {value}")
        if not (math.isfinite(limp_timeout) and limp_timeout >= 0):
            raise BackendError(f"limp_timeout: must be >= 0 s, got {limp_timeout}")
        if not (math.isfinite(park_speed) and park_speed >= 0):
            raise BackendError(f"park_speed: must be >= 0 rad/s, got {park_speed}")
        if not 0.01 <= hold_timeout <= 1.0 or limp_timeout > 10.0 or park_timeout > 60.0:
            raise BackendError(
                "watchdog timing out of the protocol's range: hold_timeout 0.01..1 s, "
                "limp_timeout 0..10 s, park_timeout 0.1..60 s"
            )
        self.calibration = calibration or default_calibration(model)
        if self.calibration.joint_names != model.joint_names:
            raise BackendError(f"the calibration is for other joints than robot {model.name}'s")
        rate = auto_telemetry_rate(baud, 1.0 / dt) if telemetry_rate is None else telemetry_rate
        if not (math.isfinite(rate) and 1 <= rate <= 1000):
            raise BackendError(f"telemetry_rate: must be in [1, 1000] Hz, got {rate}")
        self.telemetry_rate = float(rate)
        self.ack_timeout = float(ack_timeout)
        self._configure = m.Configure(
            hold_timeout_ms=round(hold_timeout * 1000),
            limp_timeout_ms=round(limp_timeout * 1000),
            telemetry_rate_hz=round(self.telemetry_rate),
            park_speed_mrad_s=min(0xFFFF, round(park_speed * 1000)),
            park_timeout_ms=max(100, round(park_timeout * 1000)),
        )
        self.link = SerialLink(
            device,
            baud=int(baud),
            setup=(self._configure, *calibration_messages(self.calibration)),
            link_timeout=max(float(link_timeout), 4.0 / self.telemetry_rate),
            handshake_timeout=handshake_timeout,
            write_timeout=write_timeout,
            heartbeat_rate=heartbeat_rate,
            switch_interval=switch_interval,
            keep_sent_targets=keep_sent_targets,
        )
        """The protocol session (no robot model in it)."""
        self._clock = self.link._clock
        self._t0 = self._clock()
        self._base_height = 0.0
        self._q_cmd = np.array(self.calibration.rest, dtype=float)
        self._last_step_time: float | None = None
        self._clamped = 0
        self._rate_limited = 0
        self._last_clamp: str | None = None
        self._stats_cache: tuple[float, dict[str, float]] | None = None
        self._measured: tuple[m.Telemetry | None, bool, _Measured] | None = None
        self.link.wait_connected(self.link.connect())
        # An e-stop at interpreter exit too (the I/O thread is a daemon and would just vanish);
        # a weak reference, so the hook does not keep a dropped backend alive.
        ref = weakref.ref(self)

        def close_at_exit() -> None:
            backend = ref()
            if backend is not None:
                backend.close()

        self._atexit_hook = close_at_exit
        atexit.register(close_at_exit)

    # -- public API --------------------------------------------------------------------------

    @property
    def device(self) -> str:
        return self.link.device

    @property
    def baud(self) -> int:
        return self.link.baud

    @property
    def link_timeout(self) -> float:
        return self.link.link_timeout

    @property
    def firmware(self) -> m.HelloReply | None:
        """The firmware's HELLO_REPLY (version, joint count, capabilities)."""
        return self.link.firmware

    @property
    def sent_targets(self):  # noqa: ANN201 - the link's deque
        """(seq, raw int16 servo targets) of the last targets sent (``keep_sent_targets``)."""
        return self.link.sent_targets

    @property
    def rtt_samples_ms(self) -> list[float]:
        """The recent heartbeat round-trip times [ms], oldest first (up to 2000)."""
        return self.link.rtt_samples_ms

    @property
    def last_clamp(self) -> str | None:
        """Why the last clamped target was clamped (joint, value, limit), or None."""
        return self._last_clamp

    def reset(self, q: np.ndarray, *, base_height: float) -> RobotState:
        """Move nothing; remember ``base_height`` (reported as the body height, which the
        hardware does not measure) and return the measured state."""
        self._check_target(q)
        height = float(base_height)
        if not math.isfinite(height):
            raise BackendError(f"base_height: must be a finite length in m, got {base_height}")
        self._base_height = height
        return self._state(self._clock())

    def step(self, q_target: np.ndarray) -> RobotState:
        """Hand ``q_target`` (4, 3) [rad] to the I/O thread (while armed) and return the newest
        measured state. Never blocks on I/O and never raises for link trouble.

        Raises:
            BackendError: wrongly shaped targets or NaN/inf values (nothing is sent).
        """
        q = self._check_target(q_target)
        self._check_open()
        now = self._clock()
        cal, link = self.calibration, self.link
        if link.armed and link.link_ok:
            # Only targets that are sent count as clamped (disarmed, the runner hands over the
            # measured pose, which for a robot resting at a mechanical stop lies beyond the
            # calibrated limits, and none of it reaches the servos), and only by more than the
            # measurement's own rounding (CLAMP_REPORTED_BEYOND).
            clamped, mask = cal.clamp(q)
            if mask.any():
                beyond = np.abs(clamped - q) > CLAMP_REPORTED_BEYOND
                if beyond.any():
                    self._note_clamp(q, beyond)
            last = self._last_step_time
            elapsed = self.dt if last is None else min(max(now - last, 0.0), self.dt)
            limit = cal.max_speed * elapsed
            delta = clamped - self._q_cmd
            limited = np.clip(delta, -limit, limit)
            if np.any(limited != delta):
                self._rate_limited += 1
            self._q_cmd = self._q_cmd + limited
            try:
                raw = encode_angles(cal.urdf_to_servo(self._q_cmd))
            except ProtocolError as exc:  # only a calibration beyond the wire range
                raise BackendError(f"joint targets: {exc}") from None
            link.send_targets(raw)
        else:
            self._q_cmd = cal.clamp(self._measurement().q)[0]
        self._last_step_time = now
        return self._state(now)

    def arm(self) -> None:
        """Start executing targets, from the measured pose. Waits for the firmware's ACK.

        Raises:
            BackendError: not connected, link down, e-stop latched, firmware fault, or the
                firmware refused or did not answer (it is then told to disarm).
        """
        self._check_open()
        if self.link.armed:
            return
        self.link.arm(self.ack_timeout)
        self._q_cmd = self.calibration.clamp(self._measurement().q)[0]
        self._last_step_time = None

    def disarm(self) -> None:
        """Stop streaming; the firmware parks slowly at the rest pose, then removes torque."""
        self.link.disarm()

    def estop(self) -> None:
        """Emergency stop: torque off now, latched until :meth:`clear_estop`. Never raises; the
        ESTOP frame is repeated until the firmware confirms it, and sent again after every
        handshake while latched."""
        self.link.estop()

    def clear_estop(self) -> None:
        """Clear the latched e-stop (and a firmware FAULT whose cause is gone); stays disarmed.

        Raises:
            BackendError: the link is down.
        """
        self._check_open()
        self.link.clear_estop()

    def reconnect(self, device: str | None = None) -> None:
        """Close the port and connect again (to ``device`` if given), without waiting; the
        robot is disarmed afterwards and never re-armed by itself.

        Raises:
            BackendError: the backend is closed.
        """
        self._check_open()
        self.link.connect(device)

    def set_calibration(self, calibration: Calibration) -> None:
        """Use another calibration (after setting an offset, a direction or limits); sends the
        new limits and rest pose. On any error the old calibration stays in force.

        Disarmed, any valid calibration is taken. Armed (the calibration flow holds a pose),
        the change must not move the robot, and that takes both sides (protocol section 5.6):

        * this backend rebases its own commanded pose so that the servo command stays the same,
          ``q_new = new.servo_to_urdf(old.urdf_to_servo(q_old))``, and refuses, sending
          nothing, a change whose rebased pose lies outside the new limits (the firmware would
          clamp it: a jump; the firmware refuses such limits too, with BAD_STATE);
        * the caller guarantees the same rebase of the pose it holds, and calls this between
          two :meth:`step` calls, from the thread that calls :meth:`step` (the runner's command
          queue): from the next step on, its targets are in the new calibration's terms. A
          caller that kept its old URDF targets would move the robot to their new meaning (at
          the speed limit).

        While armed no targets are sent during the call, so the wait for the ACKs is bounded by
        :data:`ARMED_WAIT_SHARE` of the firmware's hold plus limp time: the firmware holds the
        pose meanwhile and never goes limp.

        Raises:
            BackendError: link down, wrong joints, the held pose outside the new limits, or the
                firmware refused the limits or the rest pose.
        """
        self._check_open()
        link = self.link
        if not link.link_ok:
            raise BackendError(f"cannot change the calibration: {link.message}")
        if calibration.joint_names != self.model.joint_names:
            raise BackendError(
                f"the calibration is for other joints than robot {self.model.name}'s"
            )
        old, armed = self.calibration, link.armed
        q_cmd = self._q_cmd
        tries = CALIBRATION_RETRIES
        if armed:
            try:
                q_cmd = rebase_pose(old, calibration, self._q_cmd)
            except GaitlabError as exc:
                raise BackendError(f"calibration not changed: {exc}") from None
            hold = (self._configure.hold_timeout_ms + self._configure.limp_timeout_ms) * 1e-3
            per_message = ARMED_WAIT_SHARE * hold / 2
            tries = max(1, math.floor(per_message / ACK_RETRY_INTERVAL) - 1)
        for msg in calibration_messages(calibration):
            cmd = link.submit(msg, max_tries=tries)
            cmd.done.wait(ACK_RETRY_INTERVAL * (tries + 1))
            if cmd.code != ErrorCode.OK:
                for previous in calibration_messages(old):
                    link.submit(previous)
                reason = cmd.error or ("no answer" if cmd.code is None else code_name(cmd.code))
                if armed and cmd.code == ErrorCode.BAD_STATE:
                    reason += ": the new limits would clamp the held pose"
                raise BackendError(f"the firmware refused the calibration ({msg.NAME}: {reason})")
        self.calibration = calibration
        self._q_cmd = q_cmd
        self._measured = None  # telemetry converted with the old calibration
        link.setup = (self._configure, *calibration_messages(calibration))

    @property
    def status(self) -> BackendStatus:
        """Armed / e-stop / link state, a message, and link statistics."""
        link = self.link
        tel = link.telemetry
        parts = [link.message]
        if tel is not None:
            parts.append(f"firmware {State(tel.state).name}")
            faults = c.fault_names(tel.faults)
            if faults:
                parts.append("faults: " + ", ".join(faults))
        if self._last_clamp is not None:
            parts.append(f"clamped {self._clamped} targets, last: {self._last_clamp}")
        return BackendStatus(
            armed=link.armed and link.link_ok,
            estopped=link.estop_latched or (tel is not None and tel.state == State.ESTOP),
            link_ok=link.link_ok,
            message="; ".join(parts),
            stats=self._cached_stats(),
        )

    @property
    def stats(self) -> dict[str, float]:
        """Link statistics plus the host's clamping and rate limiting (protocol doc, section 8)."""
        out = self.link.stats
        out["clamped_targets"] = float(self._clamped)
        out["rate_limited_targets"] = float(self._rate_limited)
        return out

    def close(self) -> None:
        """Send an e-stop (if the link allows), stop the I/O thread, close the port. Idempotent."""
        self.link.close()
        hook = getattr(self, "_atexit_hook", None)
        if hook is not None:
            atexit.unregister(hook)
            self._atexit_hook = None

    def __del__(self) -> None:
        with contextlib.suppress(Exception):
            self.close()

    # -- helpers -----------------------------------------------------------------------------

    def _cached_stats(self) -> dict[str, float]:
        """:attr:`stats`, recomputed at most every :data:`STATS_MAX_AGE` (the runner reads the
        status every tick; the percentiles are not free)."""
        now = self._clock()
        cached = self._stats_cache
        if cached is None or now - cached[0] > STATS_MAX_AGE:
            cached = (now, self.stats)
            self._stats_cache = cached
        return cached[1]

    def _check_open(self) -> None:
        if self.link.closed:
            raise BackendError("the serial backend is closed")

    def _note_clamp(self, q: np.ndarray, mask: np.ndarray) -> None:
        self._clamped += 1
        i, j = (int(k) for k in np.argwhere(mask)[0])
        value = float(q[i, j])
        lo, hi = float(self.calibration.lower[i, j]), float(self.calibration.upper[i, j])
        if value > hi:
            side = f"{1e3 * (value - hi):.1f} mrad above its upper limit {hi:+.4f} rad"
        else:
            side = f"{1e3 * (lo - value):.1f} mrad below its lower limit {lo:+.4f} rad"
        self._last_clamp = f"{self.model.joint_names[i][j]} {value:+.4f} rad, {side}"

    def _measurement(self) -> _Measured:
        """The newest telemetry in gaitlab terms, converted once per telemetry frame (the last
        command where the firmware cannot measure)."""
        tel, link_ok = self.link.telemetry, self.link.link_ok
        cached = self._measured
        if cached is not None and cached[0] is tel and cached[1] == link_ok and tel is not None:
            return cached[2]
        faults: tuple[str, ...] = ()
        battery = None
        orientation = np.array([1.0, 0.0, 0.0, 0.0])
        angular_velocity = np.zeros(3)
        imu = False
        if tel is None:
            q = self._q_cmd.copy()
        else:
            q = self.calibration.servo_to_urdf(tel.q_rad.reshape(4, 3))
            faults = c.fault_names(tel.faults)
            if not np.all(np.isfinite(q)):
                faults += ("q_unavailable",)
                q = np.where(np.isfinite(q), q, self._q_cmd)
            battery = tel.battery_voltage
            if tel.imu_valid:  # decision 10: the IMU fields mean nothing without IMU_VALID
                imu = True
                orientation = tel.orientation_wxyz
                angular_velocity = rotate_body_to_world(orientation, tel.gyro_rad_s)
        if not link_ok:
            faults += ("link_lost",)
        measured = _Measured(q, faults, battery, orientation, angular_velocity, imu)
        self._measured = (tel, link_ok, measured)
        return measured

    def _state(self, now: float) -> RobotState:
        meas = self._measurement()
        return RobotState(
            t=now - self._t0,
            q=meas.q.copy(),
            base_position=np.array([0.0, 0.0, self._base_height]),
            base_orientation=meas.orientation.copy(),
            base_angular_velocity=meas.angular_velocity.copy(),
            orientation_valid=meas.imu,
            battery_voltage=meas.battery,
            faults=meas.faults,
        )
