"""`gaitlab check-device`: the suite passes on the emulator and fails, naming the rule, on each
emulator defect (the suite can fail); the command's table, JSON and exit status.

The emulator runs in this process (a thread) so that no process start-up is paid per run; the
timing rules get a generous ``slack`` because the test machine is shared.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest

import gaitlab.serial as p
from gaitlab.serial import checks
from gaitlab.serial import messages as m
from gaitlab.serial.codes import Fault, State
from gaitlab.serial.conformance import RULES, run_checks
from gaitlab.serial.firmware import Defect

SLACK = 0.3
"""Scheduling allowance [s] on a loaded CI machine (the default is 0.02 s)."""

EVERY_RULE = [name for name, _, _ in RULES]


def _check(make_emulator, **options):
    emulator = make_emulator(**options)
    return run_checks(emulator.device, slack=SLACK)


def test_the_emulator_passes_every_rule_and_nothing_moves_without_allow_motion(make_emulator):
    emulator = make_emulator()
    q0 = p.encode_angles(emulator.q_servo)
    report = run_checks(emulator.device, slack=SLACK)
    # Every target applied was the measured pose, but for joint 0 below its lower limit (q0:
    # clamped back) or one count above it (the speed rule): nothing moved.
    assert emulator.applied_targets
    for _, raw in emulator.applied_targets:
        assert raw[1:] == q0[1:]
        assert raw[0] in (q0[0], q0[0] + 1, q0[0] - 1500)
    assert np.max(np.abs(emulator.q_servo - p.decode_angles(q0))) <= 2 * p.ANGLE_LSB
    assert emulator.state in (p.State.IDLE, p.State.LIMP)  # left disarmed
    assert [r.rule for r in report.results] == EVERY_RULE
    assert report.passed, report.table()
    figures = {r.rule: r.figure for r in report.results}
    assert figures["stall"] == "no stall observed"
    assert "HOLD after" in figures["watchdog"] and "LIMP" in figures["watchdog"]
    assert "p50" in figures["rtt"] and "Hz" in figures["telemetry_rate"]


# Each defect must fail its rule; other rules may fail only where the defect plausibly shows.
DEFECTS = [
    # Without a watchdog the stall rule fails too whenever the host stalls the emulator for
    # more than the hold time (a CI run paused it for 244 ms): that rule checks the watchdog.
    pytest.param([Defect.WATCHDOG], 0.0, "watchdog", {"watchdog", "stall"}, id="watchdog"),
    pytest.param([Defect.ESTOP], 0.0, "estop", {"estop"}, id="estop", marks=pytest.mark.slow),
    pytest.param(
        [Defect.CRC],
        0.0,
        "reject_bad_crc",
        {"reject_bad_crc", "reject_truncated", "reject_garbage"},
        id="crc",
        marks=pytest.mark.slow,
    ),
    # Defect.SEQ: in test_check_device_command_prints_the_table_or_json_and_sets_the_exit_status
    pytest.param([Defect.STALL], 0.5, "stall", {"stall"}, id="stall"),
]


@pytest.mark.parametrize(("defects", "stall", "rule", "allowed"), DEFECTS)
def test_each_defect_fails_its_rule(make_emulator, defects, stall, rule, allowed):
    report = _check(make_emulator, defects=defects, stall_once=stall)
    failed = set(report.failed_rules())
    assert rule in failed, report.table()
    assert failed <= allowed, report.table()
    assert not report.passed


@pytest.mark.slow
def test_allow_motion_moves_each_joint_a_little_and_passes(make_emulator):
    emulator = make_emulator()
    q0 = emulator.q_servo
    report = run_checks(emulator.device, allow_motion=True, slack=SLACK)
    assert report.passed, report.table()
    lower, upper, _ = emulator.limits  # what the firmware made of each target: clamped
    raw = np.array([p.decode_angles(raw) for _, raw in emulator.applied_targets])
    moved = np.clip(raw, lower, upper) - q0
    assert np.max(np.abs(moved)) <= 0.05 + p.ANGLE_LSB  # small moves only...
    assert np.all(np.count_nonzero(np.abs(moved[:, 1:]) > 2 * p.ANGLE_LSB, axis=1) <= 1)
    assert np.count_nonzero(np.max(np.abs(moved), axis=0) > 0.04) == 12  # ...of every joint


def test_a_stall_is_seen_and_handled_by_a_correct_firmware(make_emulator):
    """Decision 11: `gaitlab emulate --stall 0.5` freezes the loop once; the emulator holds and
    drops the targets queued meanwhile, and the suite still passes."""
    report = _check(make_emulator, stall_once=0.5)
    stall = next(r for r in report.results if r.rule == "stall")
    assert stall.passed and "ms stall: HOLD + WATCHDOG" in stall.figure, report.table()
    assert report.passed, report.table()


def test_check_device_command_prints_the_table_or_json_and_sets_the_exit_status(make_emulator):
    good = make_emulator()
    done = subprocess.run(
        [sys.executable, "-m", "gaitlab.app.serial_cli", "check-device", "--device", good.device],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    lines = done.stdout.splitlines()
    assert lines[0].split() == ["rule", "result", "measured", "expected"]
    assert all(any(line.startswith(rule) for line in lines) for rule in EVERY_RULE)
    assert "all rules pass" in lines[-1]

    broken = make_emulator(defects=[Defect.SEQ])
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "gaitlab.app.serial_cli",
            "check-device",
            "--json",
            "--device",
            broken.device,
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 1
    report = json.loads(done.stdout)
    assert not report["passed"] and report["device"] == broken.device
    failed = {r["rule"] for r in report["results"] if not r["passed"]}
    assert "sequence" in failed and failed <= {"sequence"}  # the defect fails its rule only


def test_check_device_refuses_bad_arguments():
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "gaitlab.app.serial_cli",
            "check-device",
            "--device",
            "/nonexistent/tty",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 2
    assert "cannot open serial port /nonexistent/tty" in done.stderr
    assert "Traceback" not in done.stderr
    done = subprocess.run(
        [sys.executable, "-m", "gaitlab.app.serial_cli", "emulate", "--defect", "nothing"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 2 and "invalid choice" in done.stderr


class _Timeline:
    """A probe replaying a telemetry timeline around a stall (the stall rule reads only these)."""

    def __init__(self, telemetry, sent):
        self.telemetry = telemetry
        self.sent = sent

    def telemetry_between(self, start, end):
        return list(self.telemetry)


class _QuietSuite(checks.Suite):
    def arm(self):
        pass

    def disarm(self):
        pass

    def stream(self, seconds, target=None):
        return 0.0


def _stall_rule_on(state, faults, applied_seq, applied_sent_ago):
    now = time.monotonic()
    tel = [
        (now - 0.60, m.Telemetry(state=State.ARMED, last_target_seq=40, mcu_time_us=0)),
        (now - 0.59, m.Telemetry(state=State.ARMED, last_target_seq=41, mcu_time_us=10_000)),
        # the device's clock jumps 540 ms: a stall
        (now - 0.05, m.Telemetry(state=state, faults=faults, last_target_seq=applied_seq,
                                 mcu_time_us=550_000)),
        (now, m.Telemetry(state=state, faults=faults, last_target_seq=applied_seq,
                          mcu_time_us=600_000)),
    ]  # fmt: skip
    sent = {50: (now - 0.30, m.Targets()), 77: (now - applied_sent_ago, m.Targets())}
    suite = _QuietSuite(_Timeline(tel, sent), allow_motion=False, telemetry_rate=100, slack=0.02)
    return checks._check_stall(suite)


def test_the_stall_rule_accepts_a_hold_resumed_by_a_fresh_target_in_the_same_step():
    """After a stall the step discards the backlog, then handles what arrived since: a fresh
    TARGETS may end the HOLD before the step's telemetry (a CI run caught the C firmware so)."""
    watchdog = int(Fault.WATCHDOG)
    figure = _stall_rule_on(State.ARMED, watchdog, applied_seq=77, applied_sent_ago=0.06)
    assert "resumed by a fresh TARGETS + WATCHDOG" in figure
    assert "HOLD + WATCHDOG" in _stall_rule_on(State.HOLD, watchdog, 41, 0.06)
    with pytest.raises(checks.CheckFailed, match="WATCHDOG not set"):
        _stall_rule_on(State.ARMED, 0, applied_seq=77, applied_sent_ago=0.06)
    with pytest.raises(checks.CheckFailed):  # the backlog applied: sent during the stall
        _stall_rule_on(State.ARMED, watchdog, applied_seq=50, applied_sent_ago=0.30)
