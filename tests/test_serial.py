"""The serial backend against the emulated firmware over real ptys; calibration files; the CLI.

Waits are conditions with timeouts, never fixed sleeps used as synchronisation; the only sleeps
pace a 300 Hz control loop, as the runner does.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import tty

import numpy as np
import pytest

import gaitlab.serial as p
from gaitlab.app.runner import RunMode, Runner
from gaitlab.backends.base import BackendError
from gaitlab.core.params import GaitParams
from gaitlab.robot.catalog import load_robot
from gaitlab.robot.generator import GaitGenerator
from gaitlab.serial import State
from gaitlab.serial.backend import (
    CLAMP_REPORTED_BEYOND,
    SerialBackend,
    auto_telemetry_rate,
    list_ports,
)
from gaitlab.serial.calibration import (
    DEFAULT_LIMIT_MARGIN,
    CalibrationError,
    default_calibration,
    load_calibration,
    save_calibration,
)
from gaitlab.serial.calibration_flow import flip_direction, rebase_pose, set_zero

RATE = 300.0


@pytest.fixture(scope="module")
def model():
    return load_robot("a1")


def wait_until(predicate, timeout=2.0):
    """Poll ``predicate()`` every millisecond until true or ``timeout`` [s]."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(1e-3)
    return True


def drive(backend, seconds, target, *, until=None):
    """Step ``target(t)`` at 300 Hz for ``seconds`` (or until ``until(state)``); return the
    states."""
    states = []
    start = time.monotonic()
    deadline = start
    while time.monotonic() - start < seconds:
        states.append(backend.step(target(time.monotonic() - start)))
        if until is not None and until(states[-1]):
            break
        deadline += 1.0 / RATE
        delay = deadline - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    return states


def sent_urdf(backend, cal):
    """The targets the backend sent, back in URDF angles: list of (seq, (4, 3) array)."""
    return [
        (seq, cal.servo_to_urdf(p.decode_angles(raw).reshape(4, 3)))
        for seq, raw in backend.sent_targets
    ]


def sway(q0, amplitude=0.15, hz=2.0):
    a = np.array([0.0, amplitude, -amplitude])
    return lambda t: q0 + a * np.sin(2 * np.pi * hz * t)


# ---------------------------------------------------------------------------- handshake


def test_handshake_configures_the_firmware_and_reads_the_measured_pose(
    model, make_emulator, make_backend
):
    emulator = make_emulator()
    backend = make_backend(emulator.device, hold_timeout=0.12, limp_timeout=0.7)
    assert backend.firmware.version == p.PROTOCOL_VERSION
    assert backend.firmware.joint_count == 12
    status = backend.status
    assert status.link_ok and not status.armed and not status.estopped
    state = backend.reset(np.zeros((4, 3)), base_height=0.2)
    assert np.allclose(state.q, emulator.q_urdf, atol=p.ANGLE_LSB)
    assert state.battery_voltage == pytest.approx(12.3)
    assert state.base_position[2] == pytest.approx(0.2)
    assert emulator.config["hold_timeout_ms"] == 120
    assert emulator.config["limp_timeout_ms"] == 700
    assert emulator.config["telemetry_rate_hz"] == pytest.approx(300)
    lower, upper, speed = emulator.limits
    cal_lo, cal_hi = backend.calibration.servo_limits()
    assert np.allclose(lower, cal_lo.ravel(), atol=p.ANGLE_LSB)
    assert np.allclose(upper, cal_hi.ravel(), atol=p.ANGLE_LSB)
    assert np.allclose(speed, backend.calibration.max_speed.ravel(), atol=1e-3)


def test_another_protocol_version_is_refused(make_emulator, make_backend):
    emulator = make_emulator(protocol_version=2)
    with pytest.raises(BackendError, match="protocol version 2.*version 1"):
        make_backend(emulator.device)
    assert not emulator.handshake_ok and not emulator.limits_set  # nothing configured
    assert emulator.state == State.IDLE and not emulator.applied_targets


def test_another_joint_count_is_refused(make_emulator, make_backend):
    emulator = make_emulator(joint_count=8)
    with pytest.raises(BackendError, match="drives 8 joints"):
        make_backend(emulator.device)
    assert not emulator.handshake_ok


def test_silent_port_and_missing_port_give_clear_errors(make_backend):
    master, slave = os.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    try:
        with pytest.raises(BackendError, match="no answer from a gaitlab firmware"):
            make_backend(os.ttyname(slave), handshake_timeout=0.3)
    finally:
        os.close(master)
        os.close(slave)
    with pytest.raises(BackendError, match="cannot open serial port /nonexistent/tty"):
        make_backend("/nonexistent/tty")


def test_auto_telemetry_rate_fits_the_baud_rate():
    """Decision 9: the largest multiple of 10 Hz that keeps TELEMETRY plus the 50 Hz
    HEARTBEAT_REPLY within 60 % of the firmware-to-host direction."""
    assert auto_telemetry_rate(1_000_000) == 300
    assert auto_telemetry_rate(115_200) == 90
    assert auto_telemetry_rate(230_400) == 190
    frame = p.Telemetry.payload_size() + p.FRAME_OVERHEAD
    replies = 50 * (p.HeartbeatReply.payload_size() + p.FRAME_OVERHEAD)
    for baud in (57_600, 115_200, 230_400, 500_000):
        rate = auto_telemetry_rate(baud)
        assert rate * frame + replies <= 0.6 * baud / 10
        assert rate == 300 or (rate + 10) * frame + replies > 0.6 * baud / 10  # the largest


def test_list_ports_returns_device_description_pairs():
    ports = list_ports()
    assert all(isinstance(d, str) and isinstance(desc, str) for d, desc in ports)


# ---------------------------------------------------------------------------- arming


def test_nothing_moves_until_armed(make_emulator, make_backend):
    emulator = make_emulator()
    backend = make_backend(emulator.device)
    before = emulator.q_servo
    far = backend.calibration.rest + 0.5
    drive(backend, 0.2, lambda t: far)
    assert not backend.sent_targets
    assert not emulator.applied_targets
    assert emulator.state == State.IDLE and not emulator.torque_on
    assert np.array_equal(emulator.q_servo, before)


def test_arm_starts_from_the_measured_pose(model, make_emulator, make_backend):
    cal = default_calibration(model)
    start_pose = cal.rest + np.array([0.05, -0.2, 0.3])  # away from anything the host assumed
    emulator = make_emulator(initial_pose=start_pose)
    backend = make_backend(emulator.device)
    measured = backend.reset(np.zeros((4, 3)), base_height=0.2).q
    assert np.allclose(measured, start_pose, atol=p.ANGLE_LSB)
    backend.arm()
    assert backend.status.armed and emulator.state == State.ARMED
    assert emulator.torque_on
    goal = cal.rest  # 0.3 rad away: must be approached at the speed limit, not jumped to
    drive(backend, 0.15, lambda t: goal)
    sent = np.array([q for _, q in sent_urdf(backend, cal)])
    step = cal.max_speed * backend.dt + p.ANGLE_LSB
    assert np.all(np.abs(sent[0] - measured) <= step)  # the first target: where the robot is
    # Then straight towards the goal, never past it, one speed-limited step per control tick
    # (a target the I/O thread had no time to send is replaced by the next: counted).
    lo, hi = np.minimum(measured, goal), np.maximum(measured, goal)
    assert np.all((sent >= lo - p.ANGLE_LSB) & (sent <= hi + p.ANGLE_LSB))
    jumps = np.any(np.abs(np.diff(sent, axis=0)) > step, axis=(1, 2))
    assert jumps.sum() <= backend.stats.get("targets_overwritten", 0)
    assert backend.stats["rate_limited_targets"] > 0  # and the limiting was reported
    assert wait_until(lambda: np.allclose(emulator.q_urdf, goal, atol=0.01))


def test_estop_latches_until_cleared_and_the_robot_stays_disarmed(
    model, make_emulator, make_backend
):
    emulator = make_emulator()
    backend = make_backend(emulator.device)
    q0 = backend.reset(np.zeros((4, 3)), base_height=0.2).q
    backend.arm()
    drive(backend, 0.1, sway(q0))
    backend.estop()
    assert backend.status.estopped and not backend.status.armed
    assert wait_until(lambda: emulator.state == State.ESTOP)
    assert not emulator.torque_on
    with pytest.raises(BackendError, match="e-stop is latched"):
        backend.arm()
    applied = len(emulator.applied_targets)
    drive(backend, 0.1, sway(q0))
    assert len(emulator.applied_targets) == applied
    assert emulator.state == State.ESTOP  # still latched

    backend.clear_estop()
    assert wait_until(lambda: not backend.status.estopped)
    assert emulator.state == State.IDLE and not emulator.torque_on
    assert not backend.status.armed
    drive(backend, 0.1, sway(q0))
    assert len(emulator.applied_targets) == applied  # cleared, but still disarmed
    backend.arm()
    drive(backend, 0.05, sway(q0))
    assert len(emulator.applied_targets) > applied


def test_closing_the_backend_sends_an_estop(make_emulator, make_backend):
    emulator = make_emulator()
    backend = make_backend(emulator.device)
    backend.arm()
    backend.close()
    backend.close()  # idempotent
    assert wait_until(lambda: emulator.state == State.ESTOP)
    assert not emulator.torque_on
    with pytest.raises(BackendError, match="closed"):
        backend.step(np.zeros((4, 3)))


def test_watchdog_holds_then_goes_limp_when_the_host_falls_silent(make_emulator, make_backend):
    emulator = make_emulator()
    backend = make_backend(emulator.device, hold_timeout=0.1, limp_timeout=0.3)
    q0 = backend.reset(np.zeros((4, 3)), base_height=0.2).q
    backend.arm()
    drive(backend, 0.2, sway(q0, amplitude=0.05))
    last_step = time.monotonic()
    assert emulator.state == State.ARMED  # streaming kept it armed

    assert wait_until(lambda: emulator.state == State.LIMP, timeout=3.0)
    log = {state: t for t, state in emulator.state_log if t >= last_step - 0.05}
    hold_after = log[State.HOLD] - last_step
    limp_after = log[State.LIMP] - log[State.HOLD]
    assert 0.09 <= hold_after <= 0.5, hold_after  # never early; late only on a busy machine
    assert 0.29 <= limp_after <= 1.0, limp_after
    # The host sees the firmware give up and disarms itself (never re-arms).
    assert wait_until(lambda: not backend.status.armed)
    assert "LIMP" in backend.status.message
    # Parking at the rest pose, then torque off.
    assert wait_until(lambda: not emulator.torque_on, timeout=3.0)
    assert np.allclose(emulator.q_servo, emulator.setpoint_servo)


# ---------------------------------------------------------------------------- faults


def test_corrupted_bytes_both_ways_never_apply_a_corrupt_target(model, make_emulator, make_backend):
    emulator = make_emulator(corrupt=0.01, seed=7)
    backend = make_backend(emulator.device)
    q0 = backend.reset(np.zeros((4, 3)), base_height=0.2).q
    backend.arm()
    link_ok = []
    drive(backend, 1.0, lambda t: (link_ok.append(backend.status.link_ok), sway(q0)(t))[1])
    assert all(link_ok)  # telemetry kept arriving...
    assert backend.stats["telemetry_received"] > 100  # ...at over a third of 300 Hz
    sent = dict(backend.sent_targets)
    applied = list(emulator.applied_targets)
    assert len(applied) > 0.5 * len(sent)  # commands kept being applied
    for seq, raw in applied:
        assert sent.get(seq) == raw  # each one exactly as the host sent it
    stats = backend.stats
    assert stats["crc_errors"] + stats["framing_errors"] > 10  # the damage was real
    assert emulator.stats["rx_crc_errors"] + emulator.stats["rx_framing_errors"] > 10
    assert stats["mcu_rx_errors"] > 0
    assert wait_until(lambda: np.allclose(emulator.q_urdf, backend.step(q0).q, atol=0.01))


def test_dropped_bytes_keep_the_link_running(make_emulator, make_backend):
    emulator = make_emulator(drop=0.01, seed=3)
    backend = make_backend(emulator.device)
    q0 = backend.reset(np.zeros((4, 3)), base_height=0.2).q
    backend.arm()
    drive(backend, 0.5, sway(q0))
    assert backend.status.link_ok and backend.status.armed
    sent = dict(backend.sent_targets)
    assert all(sent.get(seq) == raw for seq, raw in emulator.applied_targets)
    assert backend.stats["rx_dropped"] > 0


def test_unplugged_device_is_reported_quickly_and_never_raises(make_emulator, make_backend):
    emulator = make_emulator()
    backend = make_backend(emulator.device)
    q0 = backend.reset(np.zeros((4, 3)), base_height=0.2).q
    backend.arm()
    drive(backend, 0.1, sway(q0))
    emulator.disappear()
    gone = time.monotonic()
    states = drive(backend, 1.0, sway(q0), until=lambda _: not backend.status.link_ok)
    assert time.monotonic() - gone < 0.5
    status = backend.status
    assert not status.link_ok and not status.armed
    assert "link lost" in status.message
    assert "link_lost" in backend.step(q0).faults
    assert states  # step() kept returning states
    backend.disarm()
    backend.estop()  # safety calls never raise on a dead link either
    with pytest.raises(BackendError, match="cannot arm: not connected: link lost"):
        backend.arm()


def test_reconnect_after_the_device_vanished_is_disarmed(make_emulator, make_backend):
    emulator = make_emulator()
    backend = make_backend(emulator.device)
    q0 = backend.reset(np.zeros((4, 3)), base_height=0.2).q
    backend.arm()
    drive(backend, 0.1, sway(q0))
    emulator.disappear()
    assert wait_until(lambda: not backend.status.link_ok)
    replacement = make_emulator()
    backend.reconnect(replacement.device)  # returns at once; the I/O thread connects
    assert wait_until(lambda: backend.status.link_ok)
    status = backend.status
    assert not status.armed and not status.estopped
    drive(backend, 0.1, sway(q0))
    assert not replacement.applied_targets and replacement.state == State.IDLE
    backend.arm()
    drive(backend, 0.05, sway(q0))
    assert replacement.applied_targets


def test_an_estop_pressed_while_the_link_is_down_survives_the_reconnect(
    make_emulator, make_backend
):
    emulator = make_emulator()
    backend = make_backend(emulator.device)
    backend.arm()
    emulator.disappear()
    assert wait_until(lambda: not backend.status.link_ok)
    backend.estop()  # cannot reach the firmware now
    replacement = make_emulator()
    backend.reconnect(replacement.device)
    assert backend.status.estopped  # still latched while connecting...
    assert wait_until(lambda: replacement.state == State.ESTOP)  # ...and sent once connected
    assert wait_until(lambda: backend.status.link_ok)
    with pytest.raises(BackendError, match="e-stop"):
        backend.arm()
    backend.clear_estop()
    assert wait_until(lambda: not backend.status.estopped)
    assert replacement.state == State.IDLE


def test_hung_firmware_is_caught_by_the_telemetry_watchdog(make_emulator, make_backend):
    emulator = make_emulator()
    backend = make_backend(emulator.device, link_timeout=0.08)
    q0 = backend.reset(np.zeros((4, 3)), base_height=0.2).q
    backend.arm()
    drive(backend, 0.1, sway(q0))
    emulator.stall(0.4)
    hung = time.monotonic()
    drive(backend, 1.0, sway(q0), until=lambda _: not backend.status.link_ok)
    assert time.monotonic() - hung < 0.3
    assert "no telemetry" in backend.status.message
    # The firmware comes back by itself: the host sees telemetry again, stays disarmed and
    # tells the firmware to disarm too.
    assert wait_until(lambda: backend.status.link_ok, timeout=2.0)
    assert not backend.status.armed
    assert wait_until(lambda: emulator.state == State.IDLE)
    applied = len(emulator.applied_targets)
    drive(backend, 0.1, sway(q0))
    assert len(emulator.applied_targets) == applied


def test_rebooted_firmware_needs_a_reconnect_and_comes_back_disarmed(make_emulator, make_backend):
    emulator = make_emulator()
    backend = make_backend(emulator.device, link_timeout=0.1)
    q0 = backend.reset(np.zeros((4, 3)), base_height=0.2).q
    backend.arm()
    drive(backend, 0.1, sway(q0))
    emulator.reboot()  # no telemetry until a new handshake
    assert wait_until(lambda: not backend.status.link_ok, timeout=0.5)
    backend.reconnect()
    assert wait_until(lambda: backend.status.link_ok)
    assert not backend.status.armed
    assert emulator.handshake_ok and emulator.state == State.IDLE


# ---------------------------------------------------------------------------- limits


def test_targets_beyond_the_limits_are_clamped_and_reported(model, make_emulator, make_backend):
    emulator = make_emulator()
    backend = make_backend(emulator.device)
    cal = backend.calibration
    q0 = backend.reset(np.zeros((4, 3)), base_height=0.2).q
    wild = q0.copy()
    wild[0, 1] = cal.upper[0, 1] + 0.5  # RF hip beyond its upper limit
    # Disarmed nothing is sent, so nothing counts as clamped (a robot resting at a mechanical
    # stop beyond the calibrated limits once showed thousands of "clamped" targets here).
    for _ in range(20):
        backend.step(wild)
    assert backend.stats["clamped_targets"] == 0 and backend.last_clamp is None
    assert "clamped" not in backend.status.message
    backend.arm()
    # A target a few wire counts past a limit (a joint resting at it, as measured) is clamped
    # but not reported: that is the measurement's rounding, not a bad target.
    near = q0.copy()
    near[0, 1] = cal.upper[0, 1] + 0.5 * CLAMP_REPORTED_BEYOND
    drive(backend, 0.2, lambda t: near)
    assert backend.stats["clamped_targets"] == 0 and backend.last_clamp is None
    # Until the joint reaches the limit (a busy machine may need longer than the 0.15 s the
    # rate limit takes).
    at_limit = lambda state: abs(state.q[0, 1] - cal.upper[0, 1]) < 0.01  # noqa: E731
    states = drive(backend, 5.0, lambda t: wild, until=at_limit)
    assert at_limit(states[-1])
    stats = backend.stats
    assert stats["clamped_targets"] >= len(states) > 10
    assert "FR_upper_joint" in backend.last_clamp and "above its upper limit" in backend.last_clamp
    assert "clamped" in backend.status.message
    lower, upper, _ = emulator.limits
    for _, raw in list(emulator.applied_targets):  # a copy: the emulator may still append
        q = p.decode_angles(raw)
        assert np.all(q >= lower - p.ANGLE_LSB) and np.all(q <= upper + p.ANGLE_LSB)
    assert emulator.stats["targets_clamped"] == 0  # the host's clamp matched the firmware's


def test_nan_targets_never_reach_the_wire(make_emulator, make_backend):
    emulator = make_emulator()
    backend = make_backend(emulator.device)
    q0 = backend.reset(np.zeros((4, 3)), base_height=0.2).q
    backend.arm()
    drive(backend, 0.05, lambda t: q0)
    assert wait_until(lambda: backend.stats["targets_sent"] > 0)
    bad = q0.copy()
    bad[2, 2] = np.nan
    with pytest.raises(BackendError, match="NaN"):
        backend.step(bad)
    bad[2, 2] = np.inf
    with pytest.raises(BackendError, match="NaN or infinite"):
        backend.step(bad)
    with pytest.raises(BackendError, match="shape"):
        backend.step(np.zeros(12))
    drive(backend, 0.05, lambda t: q0)  # the link carries on
    assert backend.status.armed
    # Every frame sent, before and after, carried the one valid pose: nothing else went out.
    valid = p.encode_angles(backend.calibration.urdf_to_servo(q0))
    assert {raw for _, raw in backend.sent_targets} == {valid}
    assert {raw for _, raw in emulator.applied_targets} == {valid}


# The firmware's own rules (commands per state, rejected frames and their ACKs, the e-stop latch,
# clamping, the watchdog's timing) are tested on the pure state machine with a fake clock in
# tests/test_firmware.py, and against any device by tests/test_check_device.py.


# ---------------------------------------------------------------------------- calibration


def test_calibration_maps_directions_scales_and_offsets_end_to_end(
    model, make_emulator, make_backend
):
    base = default_calibration(model)
    direction = np.ones((4, 3))
    direction[:, 2] = -1  # knees turn the other way round
    offset = np.zeros((4, 3))
    offset[:, 1] = 0.6  # hip horns mounted 0.6 rad off
    scale = np.full((4, 3), 1.0)
    scale[0, 0] = 2.0  # a 2:1 linkage on one abduction
    cal = base.replace(direction=direction, offset=offset, scale=scale)
    emulator = make_emulator(calibration=cal)
    backend = make_backend(emulator.device, calibration=cal)
    q0 = backend.reset(np.zeros((4, 3)), base_height=0.2).q
    assert np.allclose(q0, cal.rest, atol=p.ANGLE_LSB)
    goal = q0 + np.array([0.05, 0.1, -0.1])
    backend.arm()
    drive(backend, 0.3, lambda t: goal)
    assert wait_until(lambda: np.allclose(emulator.q_urdf, goal, atol=0.005))
    servo = emulator.q_servo.reshape(4, 3)
    expected = direction * scale * (goal - offset)  # the documented formula, written out
    assert np.allclose(servo, expected, atol=0.01)
    assert np.allclose(backend.step(goal).q, goal, atol=0.01)


def test_calibration_mapping_round_trips(model):
    rng = np.random.default_rng(0)
    cal = default_calibration(model).replace(
        direction=rng.choice([-1.0, 1.0], size=(4, 3)),
        scale=rng.uniform(0.5, 1.4, size=(4, 3)),  # 4.1 rad x 1.4 stays within the wire range
        offset=rng.uniform(-0.3, 0.3, size=(4, 3)),
    )
    q = rng.uniform(cal.lower, cal.upper, size=(50, 4, 3))
    assert np.allclose(cal.servo_to_urdf(cal.urdf_to_servo(q)), q)
    lo, hi = cal.servo_limits()
    servo = cal.urdf_to_servo(q)
    assert np.all(servo >= lo - 1e-12) and np.all(servo <= hi + 1e-12)


def test_default_calibration_narrows_the_urdf_limits(model):
    cal = default_calibration(model)
    assert np.allclose(cal.lower, model.joint_lower + DEFAULT_LIMIT_MARGIN)
    assert np.allclose(cal.upper, model.joint_upper - DEFAULT_LIMIT_MARGIN)
    assert np.all((cal.rest >= cal.lower) & (cal.rest <= cal.upper))
    assert np.all(cal.max_speed <= model.velocity_limits)


def test_calibration_file_round_trip(model, tmp_path):
    cal = default_calibration(model).replace(offset=np.full((4, 3), 0.1))
    path = tmp_path / "cal" / "a1.json"
    save_calibration(cal, path)
    doc = json.loads(path.read_text())
    assert list(doc["joints"]) == [n for leg in model.joint_names for n in leg]
    loaded = load_calibration(path, model)
    for key in ("offset", "direction", "scale", "lower", "upper", "max_speed", "rest"):
        assert np.array_equal(getattr(loaded, key), getattr(cal, key)), key


def _edit(doc, joint=None, key=None, value=None, drop=None):
    doc = json.loads(json.dumps(doc))
    if drop is not None:
        (doc["joints"][joint] if joint else doc["joints"]).pop(drop)
    elif joint is not None:
        doc["joints"][joint][key] = value
    return doc


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda d: _edit(d, "FL_hip_joint", "direction", 0), "FL_hip_joint: 'direction'"),
        (lambda d: _edit(d, "RR_lower_joint", "scale", -1.0), "RR_lower_joint: 'scale'"),
        (lambda d: _edit(d, "FR_upper_joint", "lower", 9.0), "FR_upper_joint: 'lower'"),
        (lambda d: _edit(d, "FR_upper_joint", "upper", 5.0), "above the URDF limit"),
        (lambda d: _edit(d, "RL_hip_joint", "rest", 3.0), "RL_hip_joint: 'rest'"),
        (lambda d: _edit(d, "RL_hip_joint", "max_speed", "fast"), "must be a number"),
        (lambda d: _edit(d, "RL_hip_joint", "offset", 9.0), "wire range"),
        (lambda d: _edit(d, "FR_hip_joint", drop="offset"), "key 'offset' is missing"),
        (lambda d: _edit(d, drop="FL_lower_joint"), "'FL_lower_joint' is missing"),
        (lambda d: {**d, "joints": {**d["joints"], "tail_joint": {}}}, "unknown joint"),
        (lambda d: {**d, "version": 99}, "unsupported 'version'"),
        (lambda d: {**d, "format": "x"}, "'format'"),
    ],
)
def test_bad_calibration_files_are_refused_naming_the_problem(model, tmp_path, change, message):
    good = json.loads(default_calibration(model).to_json())
    path = tmp_path / "a1.json"
    path.write_text(json.dumps(change(good)))
    with pytest.raises(CalibrationError, match=message):
        load_calibration(path, model)


def test_unreadable_calibration_files(model, tmp_path):
    with pytest.raises(CalibrationError, match="cannot read"):
        load_calibration(tmp_path / "missing.json", model)
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(CalibrationError, match="not valid JSON"):
        load_calibration(tmp_path / "bad.json", model)


def test_set_calibration_while_disarmed_sends_the_new_limits(model, make_emulator, make_backend):
    emulator = make_emulator()
    backend = make_backend(emulator.device)
    narrower = backend.calibration.replace(upper=backend.calibration.upper - 0.1)
    backend.set_calibration(narrower)
    assert backend.calibration is narrower
    assert np.allclose(emulator.limits[1], narrower.servo_limits()[1].ravel(), atol=p.ANGLE_LSB)


def test_set_calibration_while_armed_and_holding_never_changes_the_servo_targets(
    model, make_emulator, make_backend
):
    """Protocol section 5.6: a new offset and a flipped direction while a pose is held; the
    caller rebases its pose, and the same servo targets keep flowing, the firmware stays armed."""
    emulator = make_emulator()
    backend = make_backend(emulator.device)
    old = backend.calibration
    held = backend.reset(np.zeros((4, 3)), base_height=0.2).q
    backend.arm()
    drive(backend, 0.2, lambda t: held)
    before = {raw for _, raw in backend.sent_targets}
    assert before == {p.encode_angles(old.urdf_to_servo(held).ravel())}
    new = set_zero(old, (0, 1), held, ref=held[0, 1] + 0.05)  # offset +0.05 rad
    new = flip_direction(new, (1, 2), pivot=held[1, 2] - 0.02)  # the knee reads 0.04 less
    rebased = rebase_pose(old, new, held)
    assert not np.allclose(rebased, held)  # the URDF pose does change
    sent_so_far = len(backend.sent_targets)
    clamped = emulator.stats["targets_clamped"]
    backend.set_calibration(new)
    assert backend.calibration is new and emulator.state == State.ARMED
    assert np.allclose(emulator.limits[0], new.servo_limits()[0].ravel(), atol=p.ANGLE_LSB)
    drive(backend, 0.2, lambda t: rebased)
    after = {raw for _, raw in list(backend.sent_targets)[sent_so_far:]}
    assert after == before  # bit for bit the same servo targets
    assert emulator.state == State.ARMED and emulator.stats["targets_clamped"] == clamped
    assert np.allclose(backend.step(rebased).q, rebased, atol=0.01)  # read in the new terms


def test_set_calibration_while_armed_refuses_a_pose_outside_the_new_limits(
    model, make_emulator, make_backend
):
    emulator = make_emulator()
    backend = make_backend(emulator.device)
    old = backend.calibration
    held = backend.reset(np.zeros((4, 3)), base_height=0.2).q
    backend.arm()
    drive(backend, 0.1, lambda t: held)
    limits = emulator.limits
    mirrored = flip_direction(old, (0, 0), pivot=held[0, 0] + 1.0)  # held -> held + 2 rad
    with pytest.raises(BackendError, match="outside the limits"):
        backend.set_calibration(mirrored)
    assert backend.calibration is old and emulator.state == State.ARMED
    assert all(np.array_equal(a, b) for a, b in zip(emulator.limits, limits, strict=True))


# ---------------------------------------------------------------------------- end to end


def test_runner_drives_the_gait_through_the_serial_link(model, make_emulator, make_backend):
    emulator = make_emulator()
    backend = make_backend(emulator.device)
    log = []
    runner = Runner(
        GaitGenerator(model, GaitParams()),
        backend,
        stand_up_time=0.2,
        on_tick=lambda snap: log.append((snap.t, snap.q_target.copy(), emulator.q_urdf)),
    )
    runner.start()
    try:
        runner.arm()  # executed by the control thread, which owns the backend
        assert wait_until(lambda: backend.status.armed)
        armed_at = len(log)
        assert wait_until(
            lambda: len(log) > armed_at and log[-1][0] - log[armed_at][0] > 1.0, timeout=5.0
        )
    finally:
        runner.stop()
    del log[:armed_at]
    assert runner.latest.mode == RunMode.RUNNING
    assert backend.status.armed and backend.status.link_ok
    t = np.array([entry[0] for entry in log])
    targets = np.array([entry[1] for entry in log])
    measured = np.array([entry[2] for entry in log])
    walking = t >= t[0] + 0.5  # the stride ramps up after the stand-up
    target_motion = np.ptp(targets[walking], axis=0)
    assert target_motion.max() > 0.2  # the gait really swings the legs
    # The servos follow with a lag of a few ticks (telemetry + servo time constant).
    errors = [
        np.sqrt(
            np.mean(
                (measured[walking][lag:] - targets[walking][: len(targets[walking]) - lag]) ** 2
            )
        )
        for lag in range(0, 15)
    ]
    assert min(errors) < 0.05, errors
    moving = target_motion > 0.05
    assert np.all(np.ptp(measured[walking], axis=0)[moving] > 0.5 * target_motion[moving])


def test_physical_body_reports_simulated_joints_and_imu(model, make_emulator, make_backend):
    emulator = make_emulator(physics=True)
    backend = make_backend(emulator.device)
    state = backend.reset(np.zeros((4, 3)), base_height=0.2)
    assert np.allclose(state.q, emulator.q_urdf, atol=0.02)
    assert np.allclose(state.rpy[:2], 0.0, atol=0.1)  # standing upright, from the IMU
    backend.arm()
    goal = state.q + np.array([0.0, 0.1, -0.2])
    # The simulated body may run slower than real time on a busy machine: wait for it.
    drive(backend, 5.0, lambda t: goal, until=lambda s: np.allclose(s.q, goal, atol=0.05))
    assert np.allclose(backend.step(goal).q, goal, atol=0.05)
    assert backend.status.armed


# ---------------------------------------------------------------------------- CLI


def test_cli_emulate_prints_the_device_serves_it_and_exits_cleanly_on_ctrl_c(model):
    proc = subprocess.Popen(
        [sys.executable, "-m", "gaitlab.app.serial_cli", "emulate", "--seed", "1"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        device = proc.stdout.readline().strip()
        assert device.startswith("/dev/")
        with SerialBackend(model, device) as backend:
            assert backend.firmware.version == p.PROTOCOL_VERSION
            assert backend.status.link_ok
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode in (0, 130)
    assert "Traceback" not in err and "Traceback" not in out
    assert "emulator stopped" in err


def test_cli_ports_and_bad_options():
    done = subprocess.run(
        [sys.executable, "-m", "gaitlab.app.serial_cli", "ports"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert done.returncode == 0 and done.stdout.strip()
    bad = subprocess.run(
        [sys.executable, "-m", "gaitlab.app.serial_cli", "emulate", "--corrupt", "2"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert bad.returncode == 2 and "fraction" in bad.stderr and "Traceback" not in bad.stderr
