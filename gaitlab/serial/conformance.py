"""``gaitlab check-device``: a conformance suite for any device that speaks the protocol.

:func:`run_checks` runs every rule of :data:`RULES` against a device (the Python emulator, the
native C firmware, a real board) and returns a :class:`CheckReport`: per rule pass/fail, the
measured figure and what was expected. Each rule is one function of the suite; a rule that
raises fails with the reason and the suite goes on (after a failed handshake the rest fail).

What the suite sends (safety): after the handshake it reads the measured pose ``q0`` and
configures limits around it (every joint ``q0 +- 0.1 rad``, joint 0's lower limit exactly at
``q0``) and the rest pose ``q0``, so that parking goes nowhere.

* Without ``allow_motion`` every TARGETS frame holds ``q0`` exactly, except joint 0 set
  0.3 rad *below* its lower limit (clamped back to ``q0``: the TARGET_CLAMPED event shows that
  a frame was applied, nothing moves) and, in the speed rule, joint 0 one count (0.2 mrad)
  above ``q0`` against a speed limit of 1 mrad/s (the firmware slews 0.2 mrad in 0.2 s).
* With ``allow_motion`` the targets rule also moves each joint in turn by 0.05 rad and back,
  at 0.25 rad/s, checking that the measured angle follows.

The stall rule must be the first to arm (``gaitlab emulate --stall S`` freezes the loop 1 s
after the first TARGETS that follows an ARM): it streams for 1.5 s, longer if a stall is seen.
"""

from __future__ import annotations

import contextlib
import json
import time
from dataclasses import asdict, dataclass, field

from gaitlab.serial import messages as m
from gaitlab.serial.checks import LINK_ALLOWANCE, RULES, CheckFailed, Suite
from gaitlab.serial.probe import Probe

__all__ = ["RULES", "CheckReport", "CheckResult", "run_checks"]


@dataclass(frozen=True)
class CheckResult:
    """One rule's outcome."""

    rule: str
    passed: bool
    figure: str
    """What was measured."""
    expected: str
    """What the protocol requires."""


@dataclass
class CheckReport:
    """Every rule's outcome for one device."""

    device: str
    allow_motion: bool
    results: list[CheckResult] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def passed(self) -> bool:
        return bool(self.results) and all(r.passed for r in self.results)

    def failed_rules(self) -> list[str]:
        return [r.rule for r in self.results if not r.passed]

    def to_json(self) -> str:
        return json.dumps(
            {
                "device": self.device,
                "allow_motion": self.allow_motion,
                "passed": self.passed,
                "seconds": round(self.seconds, 3),
                "results": [asdict(r) for r in self.results],
            },
            indent=2,
        )

    def table(self) -> str:
        """The printed table: rule, PASS/FAIL, figure, expected."""
        rows = [("rule", "result", "measured", "expected")]
        rows += [
            (r.rule, "PASS" if r.passed else "FAIL", r.figure, r.expected) for r in self.results
        ]
        widths = [max(len(row[i]) for row in rows) for i in range(3)]
        lines = [
            f"{a:{widths[0]}}  {b:{widths[1]}}  {c:{widths[2]}}  {d}".rstrip()
            for a, b, c, d in rows
        ]
        lines.insert(1, "-" * max(len(line) for line in lines))
        verdict = "all rules pass" if self.passed else f"FAILED: {', '.join(self.failed_rules())}"
        lines.append(f"{self.device}: {verdict} ({self.seconds:.1f} s)")
        return "\n".join(lines)


def run_checks(
    device: str,
    baud: int = 1_000_000,
    allow_motion: bool = False,
    *,
    telemetry_rate: int = 100,
    slack: float = LINK_ALLOWANCE,
) -> CheckReport:
    """Run every rule against ``device``; never raises for what the device does.

    Args:
        device: port name, pty path or pyserial URL.
        baud: baud rate of a UART (ignored by USB-CDC and ptys).
        allow_motion: move each joint by up to 0.05 rad, slowly (see the module docstring).
        telemetry_rate: the rate [Hz] the suite configures.
        slack: transport and scheduling allowance [s] of the timing rules (a shared CI machine
            needs more than a quiet desk).

    Raises:
        BackendError: the port cannot be opened.
    """
    started = time.monotonic()
    report = CheckReport(device=device, allow_motion=allow_motion)
    probe = Probe(device, baud)
    suite = Suite(probe, allow_motion=allow_motion, telemetry_rate=telemetry_rate, slack=slack)
    try:
        for name, rule, expected in RULES:
            if name not in ("version_refusal", "handshake") and not suite.handshake_ok:
                report.results.append(CheckResult(name, False, "not run: no handshake", expected))
                continue
            try:
                figure, passed = rule(suite), True
            except (CheckFailed, TimeoutError) as exc:
                figure, passed = str(exc), False
            if probe.error:
                figure, passed = f"{figure}; {probe.error}", False
            report.results.append(CheckResult(name, passed, figure, expected))
    finally:
        _leave_disarmed(probe)
        probe.close()
    report.seconds = time.monotonic() - started
    return report


def _leave_disarmed(probe: Probe) -> None:
    """Leave the device disarmed (never armed by a suite that stopped half-way)."""
    with contextlib.suppress(TimeoutError, OSError):
        probe.request(m.Disarm(), tries=2)
