"""Reconnecting the serial backend (issue 8): connecting never blocks the control loop, the
status shows the link as it is, the robot stays safe; and writes that a busy machine merely
delayed are no timeouts.

An unresponsive device is the emulator stalled (it reads and answers nothing; the host can still
write into the pty). Waits are conditions polled with generous timeouts, never fixed sleeps.
"""

from __future__ import annotations

import os
import time
import tty

import numpy as np
import pytest
import serial

import gaitlab.serial as p
from gaitlab.app.runner import RunMode, Runner
from gaitlab.backends.base import BackendError
from gaitlab.core.params import GaitParams
from gaitlab.robot.catalog import load_robot
from gaitlab.robot.generator import GaitGenerator
from gaitlab.serial import State
from gaitlab.serial.backend import SerialBackend
from gaitlab.serial.port import open_port, port_fd, write_all

HANDSHAKE_TIMEOUT = 2.0
"""The default: 10 HELLOs, 0.2 s apart."""

FOREVER = 600.0
"""A stall that outlasts any test: the device answers again only on resume()."""


@pytest.fixture(scope="module")
def model():
    return load_robot("a1")


def wait_until(predicate, timeout=5.0):
    """Poll ``predicate()`` every millisecond until true or ``timeout`` [s]."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(1e-3)
    return True


@pytest.fixture
def pty_pair():
    master, slave = os.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    os.set_blocking(master, False)
    yield master, os.ttyname(slave)
    for fd in (master, slave):
        os.close(fd)


def read_available(fd):
    out = bytearray()
    while True:
        try:
            chunk = os.read(fd, 65536)
        except BlockingIOError:
            return bytes(out)
        if not chunk:
            return bytes(out)
        out += chunk


# ---------------------------------------------------------------------------- the control loop


def test_reconnect_to_an_unresponsive_device_keeps_the_control_loop_ticking(
    model, make_emulator, make_backend
):
    emulator = make_emulator()
    backend = make_backend(emulator.device, handshake_timeout=HANDSHAKE_TIMEOUT)
    runner = Runner(GaitGenerator(model, GaitParams()), backend, stand_up_time=0.2)
    runner.start()
    try:
        runner.arm()
        assert wait_until(lambda: backend.status.armed)
        emulator.stall(FOREVER)
        assert wait_until(lambda: not backend.status.link_ok)  # the telemetry watchdog

        runner.reconnect()
        assert wait_until(lambda: "connecting to" in backend.status.message)
        tick0 = runner.latest.tick
        status = backend.status
        assert not status.link_ok and not status.armed
        # The loop ticks on while the handshake waits for an answer that cannot come. (Before
        # the fix the control thread sat in the handshake: no tick for 2 s, then 51 Hz.)
        assert wait_until(lambda: runner.latest.tick >= tick0 + 100, timeout=HANDSHAKE_TIMEOUT)
        assert "connecting to" in backend.status.message  # ...still within the attempt
        assert runner.latest.mode == RunMode.DISARMED

        # The attempt fails: the status says why, never "link ok".
        assert wait_until(
            lambda: "no reply to HELLO" in backend.status.message, timeout=HANDSHAKE_TIMEOUT + 5
        )
        status = backend.status
        assert not status.link_ok and not status.armed
        assert f"on {emulator.device}" in status.message and "after 10 tries" in status.message
        runner.arm()
        assert wait_until(lambda: "not connected" in (runner.latest.error or ""))
        assert not backend.status.armed

        # The device answers again: a reconnect brings the link back, disarmed.
        emulator.resume()
        runner.reconnect()
        assert wait_until(lambda: backend.status.link_ok)
        status = backend.status
        assert not status.armed and not status.estopped
        assert "connected to" in status.message
        # Disarmed: the 600 s stall sent the firmware straight to LIMP when its loop resumed
        # (decision 11); a HELLO would have disarmed an ARMED or HOLD firmware too.
        assert wait_until(lambda: emulator.state in (State.IDLE, State.LIMP))
        applied = len(emulator.applied_targets)
        tick = runner.latest.tick
        assert wait_until(lambda: runner.latest.tick >= tick + 30)
        assert runner.latest.mode == RunMode.DISARMED  # never re-armed by itself
        assert len(emulator.applied_targets) == applied
        runner.arm()
        assert wait_until(lambda: backend.status.armed)
        assert wait_until(lambda: len(emulator.applied_targets) > applied)
        assert emulator.state == State.ARMED
    finally:
        runner.stop()


# ---------------------------------------------------------------------------- the status


def test_reconnect_returns_at_once_and_the_status_shows_the_link_as_it_is(
    make_emulator, make_backend
):
    healthy, unresponsive = make_emulator(), make_emulator()
    unresponsive.stall(FOREVER)
    backend = make_backend(healthy.device)
    q0 = backend.reset(np.zeros((4, 3)), base_height=0.2).q
    backend.arm()

    backend.reconnect(unresponsive.device)
    # Returned before any handshake could finish (the device never answers).
    status = backend.status
    assert not status.link_ok and not status.armed
    assert f"connecting to {unresponsive.device}" in status.message
    with pytest.raises(BackendError, match="cannot arm: not connected: connecting to"):
        backend.arm()
    # The replaced link still streams telemetry until its thread lets go of the port: it must
    # never speak for the new one.
    seen = []
    deadline = time.monotonic() + 0.5
    while time.monotonic() < deadline:
        state = backend.step(q0)  # nothing is sent; the state says the link is down
        seen.append((backend.status.link_ok, "link_lost" in state.faults))
        time.sleep(1 / 300)
    assert all(not ok and lost for ok, lost in seen)
    assert wait_until(lambda: "no reply to HELLO" in backend.status.message, timeout=10)
    assert not backend.status.link_ok

    backend.reconnect("/nonexistent/tty")
    assert wait_until(lambda: "cannot open serial port /nonexistent/tty" in backend.status.message)
    assert not backend.status.link_ok
    with pytest.raises(BackendError, match="cannot arm: not connected: cannot open"):
        backend.arm()

    applied = len(healthy.applied_targets)
    backend.reconnect(healthy.device)
    assert wait_until(lambda: backend.status.link_ok)
    assert not backend.status.armed
    backend.arm()
    assert wait_until(
        lambda: (backend.step(q0), len(healthy.applied_targets) > applied)[1], timeout=5
    )


def test_an_estop_pressed_while_connecting_stays_latched_and_is_sent_once_connected(
    make_emulator, make_backend
):
    emulator = make_emulator()
    backend = make_backend(emulator.device, handshake_timeout=10.0)
    backend.arm()
    emulator.stall(FOREVER)
    backend.reconnect()
    backend.estop()  # nothing to send it to yet
    status = backend.status
    assert status.estopped and not status.armed and not status.link_ok
    emulator.resume()  # the handshake in progress now gets its answer
    assert wait_until(lambda: backend.status.link_ok, timeout=10)
    assert wait_until(lambda: emulator.state == State.ESTOP)
    assert backend.status.estopped
    with pytest.raises(BackendError, match="e-stop is latched"):
        backend.arm()


def test_the_constructor_still_refuses_a_port_that_cannot_be_opened(model):
    with pytest.raises(BackendError, match="cannot open serial port /nonexistent/tty"):
        SerialBackend(model, "/nonexistent/tty")


# ---------------------------------------------------------------------------- writes


def test_a_write_delayed_by_the_scheduler_is_no_timeout(pty_pair, monkeypatch):
    master, device = pty_pair
    port = open_port(device, 1_000_000, write_timeout=0.02)
    try:
        frame = p.encode_frame(p.Heartbeat(host_time_us=1), 0)
        real_write = os.write

        def descheduled_write(fd, data):
            time.sleep(0.05)  # the thread loses the CPU (or waits for the GIL) around the call
            return real_write(fd, data)

        monkeypatch.setattr(os, "write", descheduled_write)
        assert write_all(port, frame, 0.02, fd=port_fd(port))
        # pyserial 3.5's own timeout calls this a timeout although every byte went out: it
        # declared healthy links lost on a busy machine.
        with pytest.raises(serial.SerialTimeoutException):
            port.write(frame)
        monkeypatch.undo()
        received = bytearray()
        assert wait_until(
            lambda: (received.extend(read_available(master)), len(received) >= 2 * len(frame))[1]
        )
        assert bytes(received) == frame * 2  # both writes complete
    finally:
        port.close()


def test_a_port_nobody_reads_times_out(pty_pair):
    _, device = pty_pair
    port = open_port(device, 1_000_000, write_timeout=0.05)
    try:
        start = time.monotonic()
        assert not write_all(port, bytes(1 << 20), 0.05, fd=port_fd(port))  # buffer fills
        assert time.monotonic() - start < 5.0  # gave up, did not block
    finally:
        port.close()
