"""Fixtures shared by the serial tests: an emulated firmware on a pty and backends to it."""

from __future__ import annotations

import pytest

from gaitlab.realtime import freeze_heap
from gaitlab.robot.catalog import load_robot
from gaitlab.serial.backend import SerialBackend
from gaitlab.serial.emulator import FirmwareEmulator


def pytest_collection_finish(session):
    """Every test module is imported: freeze what the imports built, as gaitlab's own processes
    do (gaitlab.realtime), so that a full garbage collection of this big process cannot stall
    an emulator's loop thread (in this process) for a hundred milliseconds."""
    freeze_heap()


@pytest.fixture(scope="module")
def a1_model():
    return load_robot("a1")


@pytest.fixture
def make_emulator(a1_model):
    """``make(**options)``: a started FirmwareEmulator for the A1 (stopped after the test)."""
    made = []

    def make(**kwargs):
        emulator = FirmwareEmulator(a1_model, **kwargs).start()
        made.append(emulator)
        return emulator

    yield make
    for emulator in made:
        emulator.stop()


@pytest.fixture
def make_backend(a1_model):
    """``make(device, **options)``: a SerialBackend for the A1 (closed after the test)."""
    made = []

    def make(device, **kwargs):
        kwargs.setdefault("keep_sent_targets", 100_000)
        # Tests not about link loss must not lose the link when the machine is busy.
        kwargs.setdefault("link_timeout", 0.3)
        backend = SerialBackend(a1_model, device, **kwargs)
        made.append(backend)
        return backend

    yield make
    for backend in made:
        backend.close()
