"""Browsers come and go: nothing grows (threads, viser's buffers, the app's per-client state),
nothing is logged as an error, and the scene is rendered only while someone watches."""

from __future__ import annotations

import logging
import threading
import time

import pytest
import viser_client

from gaitlab.app.runner import Runner
from gaitlab.app.web import GaitlabApp
from gaitlab.backends.kinematic import KinematicBackend
from gaitlab.robot.catalog import load_robot
from gaitlab.robot.generator import GaitGenerator
from gaitlab.robot.presets import PresetLibrary


def wait_for(condition, timeout=20.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.02)
    return False


@pytest.fixture
def app(tmp_path):
    model = load_robot("a1")
    runner = Runner(GaitGenerator(model), KinematicBackend(model))
    app = GaitlabApp(runner, port=0, presets=PresetLibrary(user_dir=tmp_path))
    yield app
    app.close()


def visit(app, frames: int = 2) -> None:
    """One browser visit: connect, be counted as a client, receive the scene and ``frames``
    rendered frames, leave."""
    with viser_client.connect(app.port, f"http://127.0.0.1:{app.port}") as ws:
        ws.send(viser_client.encode(viser_client.CAMERA))
        assert wait_for(lambda: app.server.get_clients())
        start = app.frames
        assert wait_for(lambda: app.frames > start + frames, timeout=20.0 + frames / 10), (
            "no frames rendered for a client"
        )
        for _ in range(5):  # read what the server sends meanwhile
            ws.recv(timeout=5)
    assert wait_for(lambda: not app.server.get_clients())
    # The render thread forgets a departed browser within one frame period.
    assert wait_for(lambda: not app._followed)


def sizes(app) -> dict[str, int]:
    websock = app.server._websock_server
    # viser runs callbacks on a thread pool that starts its workers lazily, one more whenever
    # callbacks overlap (up to its max_workers): bounded, and counted apart below.
    threads = [t.name for t in threading.enumerate()]
    return {
        "threads": sum(not name.startswith("ThreadPoolExecutor") for name in threads),
        "clients": len(websock._client_state_from_id),
        "broadcast_messages": len(websock._broadcast_buffer.message_from_id),
        "broadcast_cursors": len(websock._broadcast_buffer.generator_cursors),
        "followed": len(app._followed),
        "panels": len(app.panels),
    }


def test_connection_churn_grows_nothing_and_logs_no_error(app, caplog):
    caplog.set_level(logging.WARNING)
    for _ in range(3):  # the first visits start viser's workers and the scene's lazy nodes
        visit(app)
    # One long visit: the (kinematic, odometry) robot walks past the grid's first step and the
    # plots fill, so every node and widget property has had its first update.
    visit(app, frames=150)
    first = sizes(app)
    visits = 8
    for _ in range(visits):
        visit(app)
    after = sizes(app)
    # viser keeps the newest update of each scene node and widget property for late joiners:
    # a few appear when a node is first updated, none per visit.
    grown = after.pop("broadcast_messages") - first.pop("broadcast_messages")
    assert grown < visits, f"viser's broadcast buffer grew by {grown} in {visits} visits"
    assert after == first, f"{first} -> {after}"
    pool = app.server._thread_executor
    assert sum(t.name.startswith("ThreadPoolExecutor") for t in threading.enumerate()) <= (
        pool._max_workers
    )
    assert after["clients"] == after["broadcast_cursors"] == after["followed"] == 0
    assert after["panels"] == 0  # each browser's own widgets left with it
    assert app.lock.holder is None
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]


def test_no_rendering_while_nobody_watches(app):
    assert wait_for(lambda: app.control.latest is not None)
    time.sleep(0.5)  # an idle period that would hold 15 frames at 30 Hz
    frames = app.frames
    time.sleep(0.5)
    assert app.frames == frames
    visit(app)
    assert app.frames > frames


def test_viser_message_events_are_never_set_from_a_foreign_thread(app):
    """viser set its buffers' asyncio.Event from any thread, which iterated the event's waiters
    while the event loop changed them ("deque mutated during iteration" in a soak). The set()
    off the loop thread must not touch the waiters; the loop's own wake-up still delivers."""

    class Exploding(list):
        def __iter__(self):
            raise AssertionError("waiters iterated off the event loop's thread")

    buffer = app.server._websock_server._broadcast_buffer
    event = buffer.message_event
    waiters = event._waiters
    event._waiters = Exploding(waiters)
    try:
        event.set()  # from this (foreign) thread: a no-op
    finally:
        event._waiters = waiters
    visit(app)  # and messages still flow: a browser visit gets its frames
