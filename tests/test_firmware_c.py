"""The C reference firmware (``firmware/``): its unit tests, its native build on a pty driven by
gaitlab's own host code, its Cortex-M build, and byte-for-byte agreement with the Python codec.

The native firmware runs as a separate process (``firmware/build/gaitlab-fw-host``), so these
tests observe it only through the wire: telemetry, replies and ACKs. Waits poll with deadlines.
(``tests/test_firmware.py`` tests the Python state machine, ``gaitlab.serial.firmware``.)
"""

from __future__ import annotations

import contextlib
import os
import re
import select
import shutil
import signal
import subprocess
import time
import tty
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

import gaitlab.serial as p
from gaitlab.serial import ErrorCode, Fault, State, TelemetryFlag
from gaitlab.serial.calibration import default_calibration
from gaitlab.serial.conformance import run_checks

FIRMWARE = Path(__file__).resolve().parent.parent / "firmware"
HOST_BINARY = FIRMWARE / "build" / "gaitlab-fw-host"
CODEC_BINARY = FIRMWARE / "build" / "gaitlab-fw-codec"

pytestmark = pytest.mark.skipif(
    shutil.which("make") is None or shutil.which("cc") is None,
    reason="the C firmware needs make and a C compiler (cc); CI installs Debian's gcc and make",
)


def _make(*targets: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        ["make", "-C", str(FIRMWARE), *targets], capture_output=True, text=True, timeout=300
    )


@pytest.fixture(scope="module")
def built() -> None:
    """Build the native firmware and the codec tool once per module."""
    result = _make("host", "codec")
    assert result.returncode == 0, result.stdout + result.stderr


@contextlib.contextmanager
def firmware_process(*args: str) -> Iterator[str]:
    """Run the native firmware with ``args``; yield its pty path (the first stdout line). On
    exit it gets SIGTERM and must stop cleanly."""
    proc = subprocess.Popen(
        [str(HOST_BINARY), *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout is not None
        ready, _, _ = select.select([proc.stdout], [], [], 10.0)
        assert ready, "the firmware printed no pty path"
        device = proc.stdout.readline().strip()
        assert device.startswith("/dev/"), device
        yield device
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            _, err = proc.communicate(timeout=5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()
            raise AssertionError("the firmware did not stop on SIGTERM") from None
    assert proc.returncode == 0, err
    assert "stopped:" in err


def rest_pose_args(model) -> list[str]:
    """--initial-pose: the A1's rest pose in servo angles, where the robot would lie at boot."""
    cal = default_calibration(model)
    pose = cal.urdf_to_servo(cal.rest).ravel()
    return ["--initial-pose", ",".join(f"{v:.6f}" for v in pose)]


class RawHost:
    """A bare host on the pty: sends frames, collects what the firmware sends (with times)."""

    def __init__(self, device: str) -> None:
        self.fd = os.open(device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        tty.setraw(self.fd)
        self.decoder = p.FrameDecoder()
        self.seq = 0
        self.received: list[tuple[float, p.Message]] = []
        """(arrival time [s], message), everything the firmware sent."""
        self.cursor = 0
        self.found_at = 0.0

    def close(self) -> None:
        os.close(self.fd)

    def send_bytes(self, data: bytes) -> None:
        os.write(self.fd, data)

    def send(self, msg: p.Message) -> int:
        seq = self.seq
        self.seq = (seq + 1) & 0xFFFF
        self.send_bytes(p.encode_frame(msg, seq))
        return seq

    def pump(self, timeout: float) -> None:
        """Read for up to ``timeout`` [s], returning early once something arrived."""
        ready, _, _ = select.select([self.fd], [], [], max(0.0, timeout))
        if not ready:
            return
        with contextlib.suppress(BlockingIOError):
            data = os.read(self.fd, 65536)
            now = time.monotonic()
            self.received.extend((now, f.message) for f in self.decoder.feed_frames(data))

    def wait_for(self, predicate: Callable[[p.Message], bool], timeout: float = 2.0) -> p.Message:
        """The next message (after the one the previous wait found) for which ``predicate``
        holds; :attr:`found_at` is when it arrived."""
        deadline = time.monotonic() + timeout
        while True:
            while self.cursor < len(self.received):
                at, msg = self.received[self.cursor]
                self.cursor += 1
                if predicate(msg):
                    self.found_at = at
                    return msg
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise AssertionError("the firmware did not send the expected message in time")
            self.pump(remaining)

    def request(self, msg: p.Message) -> int:
        """Send a command and return its ACK code."""
        seq = self.send(msg)
        ack = self.wait_for(
            lambda m: isinstance(m, p.Ack) and m.acked_seq == seq and m.acked_type == msg.TYPE
        )
        assert isinstance(ack, p.Ack)
        return ack.code

    def telemetry(self, timeout: float = 1.0) -> p.Telemetry:
        """The next telemetry: after a :meth:`request`, one sent after the ACK."""
        msg = self.wait_for(lambda m: isinstance(m, p.Telemetry), timeout)
        assert isinstance(msg, p.Telemetry)
        return msg

    def handshake(self, *, hold_ms: int = 100, limp_ms: int = 1000, rate: int = 300) -> None:
        self.seq = 0
        self.send(p.Hello())
        self.wait_for(lambda m: isinstance(m, p.HelloReply))
        config = p.Configure(
            hold_timeout_ms=hold_ms,
            limp_timeout_ms=limp_ms,
            telemetry_rate_hz=rate,
            park_speed_mrad_s=500,
            park_timeout_ms=3000,
        )
        assert self.request(config) == ErrorCode.OK
        limits = p.SetLimits.from_radians(np.full(12, -3.0), np.full(12, 3.0), np.full(12, 5.0))
        assert self.request(limits) == ErrorCode.OK
        assert self.request(p.SetRest(q=(0,) * 12)) == ErrorCode.OK


@pytest.fixture
def raw_host(built) -> Iterator[Callable[..., RawHost]]:
    """``connect(*firmware_args)``: a RawHost on a freshly started native firmware."""
    with contextlib.ExitStack() as stack:

        def connect(*args: str) -> RawHost:
            device = stack.enter_context(firmware_process(*args))
            host = RawHost(device)
            stack.callback(host.close)
            return host

        yield connect


def poll(predicate: Callable[[], bool], timeout: float = 3.0) -> bool:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(2e-3)
    return True


# ---------------------------------------------------------------------------- builds


def test_the_core_unit_tests_pass():
    result = _make("test")
    assert result.returncode == 0, result.stdout + result.stderr
    assert re.search(r"all \d+ checks passed", result.stdout)


@pytest.mark.skipif(
    shutil.which("arm-none-eabi-gcc") is None,
    reason="no arm-none-eabi-gcc (Debian package gcc-arm-none-eabi; CI installs it)",
)
def test_the_core_builds_freestanding_for_a_cortex_m4_and_reports_its_size():
    result = _make("arm")
    assert result.returncode == 0, result.stdout + result.stderr
    assert re.search(r"text\s+data\s+bss", result.stdout)
    found = re.search(r"flash (\d+) bytes \(text \+ data\), RAM (\d+) bytes", result.stdout)
    assert found, result.stdout
    flash, ram = int(found[1]), int(found[2])
    assert 1000 < flash < 64 * 1024 and 0 < ram < 16 * 1024  # a small MCU holds it


def test_a_bad_option_is_one_clear_line(built):
    result = subprocess.run(
        [str(HOST_BINARY), "--stall", "soon"], capture_output=True, text=True, timeout=10
    )
    assert result.returncode == 2
    assert result.stdout == ""
    assert result.stderr.count("\n") == 1 and "--stall" in result.stderr


# ---------------------------------------------------------------------------- with gaitlab's host


def test_gaitlab_drives_the_c_firmware_through_the_serial_backend(built, a1_model, make_backend):
    with firmware_process(*rest_pose_args(a1_model)) as device:
        backend = make_backend(device)
        reply = backend.firmware
        assert reply is not None and reply.version == p.PROTOCOL_VERSION
        assert reply.capabilities & p.Capability.POSITION_FEEDBACK
        q0 = backend.reset(np.zeros((4, 3)), base_height=0.2).q
        before = backend.step(q0 + 0.1).q
        assert np.allclose(before, q0, atol=2e-3)  # nothing moves before ARM
        backend.arm()
        target = q0 + np.array([0.0, 0.08, -0.12])
        start = time.monotonic()
        deadline = start
        while time.monotonic() - start < 1.0:  # 300 Hz, as the runner does
            state = backend.step(target)
            deadline += 1.0 / 300.0
            time.sleep(max(0.0, deadline - time.monotonic()))
        assert np.allclose(state.q, target, atol=2e-3)  # measured in telemetry
        stats = backend.stats
        assert stats["targets_sent"] > 30 and stats["telemetry_received"] > 30
        assert stats["mcu_rx_errors"] == 0 and stats["crc_errors"] == 0
        assert backend.status.armed and "ARMED" in backend.status.message


def test_reconnect_after_the_host_closed_the_port(built, a1_model, make_backend):
    with firmware_process(*rest_pose_args(a1_model)) as device:
        first = make_backend(device)
        first.arm()
        first.close()  # sends ESTOP, closes the port
        second = make_backend(device)  # a new `gaitlab serve` on the same pty
        status = second.status
        assert status.link_ok and status.estopped  # the e-stop survived the new HELLO
        second.clear_estop()
        assert poll(lambda: not second.status.estopped)
        assert not second.status.armed  # disarmed after CLEAR
        second.arm()
        assert second.status.armed


def test_the_c_firmware_passes_the_conformance_suite(built):
    with firmware_process("--stall", "0.5") as device:
        report = run_checks(device)
    assert report.passed, report.table()
    stall = next(r for r in report.results if r.rule == "stall")
    assert "stall:" in stall.figure  # the injected stall was observed, not skipped


# ---------------------------------------------------------------------------- protocol rules


def test_watchdog_holds_then_goes_limp(raw_host):
    host = raw_host()
    host.handshake(hold_ms=100, limp_ms=300)
    assert host.request(p.Arm()) == ErrorCode.OK
    end = time.monotonic() + 0.2
    while time.monotonic() < end:
        last_sent = time.monotonic()
        host.send(p.Targets(q=(1000,) * 12))
        host.pump(1 / 300)
    hold = host.wait_for(lambda m: isinstance(m, p.Telemetry) and m.state == State.HOLD)
    assert isinstance(hold, p.Telemetry)
    assert host.found_at - last_sent >= 0.095  # never early (arrival can only be later)
    assert hold.faults & Fault.WATCHDOG
    assert hold.flags & TelemetryFlag.TORQUE_ON  # holding the last target
    limp = host.wait_for(lambda m: isinstance(m, p.Telemetry) and m.state == State.LIMP)
    assert isinstance(limp, p.Telemetry) and limp.faults & Fault.WATCHDOG
    # On the firmware's clock: LIMP 300 ms after HOLD (each seen within a telemetry period).
    assert (limp.mcu_time_us - hold.mcu_time_us) * 1e-6 >= 0.29
    # Parking at the rest pose (all zero), then torque off.
    off = host.wait_for(
        lambda m: isinstance(m, p.Telemetry) and not m.flags & TelemetryFlag.TORQUE_ON, 3.0
    )
    assert isinstance(off, p.Telemetry)
    assert max(abs(v) for v in off.q) <= 60  # within 0.01 rad (50 counts) and one step


def test_estop_latches_across_hello_and_clear_leaves_it_disarmed(raw_host):
    host = raw_host()
    assert host.request(p.Estop()) == ErrorCode.OK  # also before the handshake
    host.handshake()
    assert host.telemetry().state == State.ESTOP
    assert host.request(p.Arm()) == ErrorCode.ESTOP_LATCHED
    host.send(p.Hello())
    reply = host.wait_for(lambda m: isinstance(m, p.HelloReply))
    assert isinstance(reply, p.HelloReply) and reply.state == State.ESTOP
    assert host.request(p.ClearEstop()) == ErrorCode.OK
    tel = host.telemetry()
    assert tel.state == State.IDLE and not tel.flags & TelemetryFlag.TORQUE_ON


def test_heartbeats_before_the_handshake_are_ignored(raw_host):
    host = raw_host()
    host.send(p.Heartbeat(host_time_us=5))
    assert host.request(p.Arm()) == ErrorCode.NO_HANDSHAKE  # answered after the heartbeat
    assert not any(isinstance(m, p.HeartbeatReply) for _, m in host.received)
    host.handshake()
    host.send(p.Heartbeat(host_time_us=77))
    reply = host.wait_for(lambda m: isinstance(m, p.HeartbeatReply))
    assert isinstance(reply, p.HeartbeatReply) and reply.host_time_us == 77


def test_corrupt_frames_are_counted_answered_by_type_and_the_link_resyncs(raw_host):
    host = raw_host()
    host.handshake()
    base = host.telemetry().rx_errors
    arm = p.encode_frame(p.Arm(), 50)
    host.send_bytes(p.encode_body(p.Arm.TYPE, 51, b"", crc_delta=1))  # bad CRC
    host.send_bytes(arm[:-4] + b"\x00")  # truncated
    host.send_bytes(b"\x00" + bytes(range(1, 255)) * 2 + b"\x00")  # oversize garbage
    host.send_bytes(p.encode_body(0x7E, 52, b""))  # unknown type: ACK UNKNOWN_TYPE
    host.send_bytes(p.encode_body(p.Disarm.TYPE, 53, b"\x01"))  # wrong size: ACK BAD_LENGTH
    host.send_bytes(p.encode_body(p.Targets.TYPE, 54, b"\x00\x80" * 12))  # -32768: no answer
    acks = {}
    while len(acks) < 2:
        ack = host.wait_for(lambda m: isinstance(m, p.Ack))
        assert isinstance(ack, p.Ack)
        acks[ack.acked_seq] = ack.code
    assert acks == {52: ErrorCode.UNKNOWN_TYPE, 53: ErrorCode.BAD_LENGTH}
    tel = host.wait_for(lambda m: isinstance(m, p.Telemetry) and m.rx_errors == base + 6)
    assert isinstance(tel, p.Telemetry) and tel.faults & Fault.RX_ERROR
    host.send(p.Heartbeat(host_time_us=9))  # the next good frame decodes normally
    assert host.wait_for(lambda m: isinstance(m, p.HeartbeatReply))
    assert host.telemetry().rx_errors == base + 6


def test_duplicate_and_late_targets_are_never_applied(raw_host):
    host = raw_host()
    host.handshake()
    assert host.request(p.Arm()) == ErrorCode.OK

    def send_targets(seq: int, value: int) -> None:
        host.send_bytes(p.encode_frame(p.Targets(q=(value,) * 12), seq))

    send_targets(1000, 100)
    host.wait_for(lambda m: isinstance(m, p.Telemetry) and m.q[0] == 100)
    send_targets(1000, 900)  # d = 0: a duplicate
    send_targets(990, 900)  # older than the last applied
    end = time.monotonic() + 0.1
    while time.monotonic() < end:
        host.pump(end - time.monotonic())
    after = [m for _, m in host.received[host.cursor :] if isinstance(m, p.Telemetry)]
    assert len(after) > 5
    assert all(m.q[0] == 100 and m.last_target_seq == 1000 for m in after)
    send_targets(1001, 200)  # the next one is applied
    host.wait_for(lambda m: isinstance(m, p.Telemetry) and m.last_target_seq == 1001)
    host.wait_for(lambda m: isinstance(m, p.Telemetry) and m.q[0] == 200)


def test_a_stall_holds_and_never_applies_the_targets_queued_meanwhile(raw_host):
    host = raw_host("--stall", "0.5")
    host.handshake(hold_ms=100, limp_ms=1000)
    assert host.request(p.Arm()) == ErrorCode.OK
    sent_at: dict[int, float] = {}
    end = time.monotonic() + 2.5
    while time.monotonic() < end:  # streams throughout, as the conformance rule does
        seq = host.send(p.Targets(q=(500,) * 12))
        sent_at[seq] = time.monotonic()
        host.pump(1 / 300)
    telemetry = [(t, m) for t, m in host.received if isinstance(m, p.Telemetry)]

    # The injected stall: the longest gap on the firmware's own clock (a busy host only delays
    # its reading).
    def mcu_gap(k: int) -> float:
        return ((telemetry[k][1].mcu_time_us - telemetry[k - 1][1].mcu_time_us) & 0xFFFFFFFF) * 1e-6

    i = max(range(1, len(telemetry)), key=mcu_gap)
    assert 0.4 < mcu_gap(i) < 1.5
    first_after = telemetry[i][1]
    assert first_after.state in (State.HOLD, State.LIMP)
    assert first_after.faults & Fault.WATCHDOG
    gap_start, gap_end = telemetry[i - 1][0], telemetry[i][0]
    # Sent while the loop was frozen: a frame sent just before the last telemetry of the gap's
    # start may have been read before the freeze, one just before its end after the wake-up.
    margin = 0.005
    during = {seq for seq, t in sent_at.items() if gap_start + margin < t < gap_end - margin}
    assert len(during) > 50
    applied = [
        (m.last_target_seq, round(sent_at[m.last_target_seq] - gap_end, 4))
        for _, m in telemetry[i:]
        if m.last_target_seq in during
    ]
    assert not applied, (round(gap_start - gap_end, 4), applied[:5])
    # Targets sent after the stall are applied: ARMED again.
    assert any(
        m.state == State.ARMED and sent_at.get(m.last_target_seq, 0.0) > gap_end
        for _, m in telemetry[i:]
    )


# ---------------------------------------------------------------------------- codec agreement


def _random_message(cls: type[p.Message], rng: np.random.Generator) -> p.Message:
    values = {}
    bounds = {"B": (0, 255), "H": (0, 65535), "I": (0, 2**32 - 1), "h": (-32767, 32767)}
    for name, code, count in cls.LAYOUT:
        lo, hi = bounds[code]
        if cls is p.Telemetry and name == "state":
            lo, hi = 0, 6
        if cls is p.Telemetry and name == "q":
            lo = -32768  # "not available" is a valid measured angle
        drawn = [int(v) for v in rng.integers(lo, hi, size=count, endpoint=True)]
        values[name] = tuple(drawn) if count > 1 else drawn[0]
    return cls(**values)


def _fields(msg: p.Message) -> list[int]:
    out: list[int] = []
    for name, _, count in msg.LAYOUT:
        value = getattr(msg, name)
        out.extend(value) if count > 1 else out.append(value)
    return out


def test_c_and_python_codecs_agree_byte_for_byte(built):
    rng = np.random.default_rng(13)
    messages = [(p.Hello(), 0), (p.Arm(), 1), (p.Ack(acked_type=0x10, acked_seq=1), 7)]
    messages.append((p.Targets.from_radians([0.0, 0.7227, -1.4455] * 4), 2))  # the doc's ties
    for cls in p.MESSAGE_TYPES.values():
        n = 300 if cls in (p.Targets, p.Telemetry) else 20
        messages += [(_random_message(cls, rng), int(rng.integers(0, 65536))) for _ in range(n)]
    lines = []
    for msg, seq in messages:
        lines.append(f"E {msg.TYPE} {seq} " + " ".join(map(str, _fields(msg))))
        lines.append("D " + p.encode_frame(msg, seq).hex())
    result = subprocess.run(
        [str(CODEC_BINARY)], input="\n".join(lines) + "\n", capture_output=True, text=True
    )
    answers = result.stdout.splitlines()
    assert len(answers) == 2 * len(messages)
    for k, (msg, seq) in enumerate(messages):
        assert answers[2 * k] == p.encode_frame(msg, seq).hex(), msg
        assert answers[2 * k + 1].split() == [str(v) for v in (msg.TYPE, seq, *_fields(msg))]
    doc_examples = [  # serial_protocol.md section 2.2, "on the wire"
        "00020101020104 0c0cbd00",
        "0003100103cebc00",
        "0003840703100101 03277f00",
        "000303020101051e0ec4e3 01051e0ec4e3 01051e0ec4e3 01071e0ec4e3 f9e300",
    ]
    assert answers[0:8:2] == [example.replace(" ", "") for example in doc_examples]
