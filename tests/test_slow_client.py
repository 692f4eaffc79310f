"""A browser that falls behind catches up by itself: the camera follows the robot again and the
panels show what the server shows.

The "browser" is a raw websocket client (tests/viser_client.py) with a tiny receive buffer that
stops reading for a while, so the server's sends block and viser keeps only the newest update
of each widget and camera property for it; then it reads again. Nothing is re-sent by hand:
the app's updates are idempotent "current state" messages, newest wins.
"""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest
import viser_client
import websockets.sync.client

from gaitlab.app.runner import Runner
from gaitlab.app.web import GaitlabApp
from gaitlab.backends.kinematic import KinematicBackend
from gaitlab.robot.catalog import load_robot
from gaitlab.robot.generator import GaitGenerator
from gaitlab.robot.presets import PresetLibrary

STALL_SECONDS = 4.0
"""How long the slow browser reads nothing."""


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    model = load_robot("a1")
    runner = Runner(GaitGenerator(model), KinematicBackend(model))
    app = GaitlabApp(runner, port=0, presets=PresetLibrary(user_dir=tmp_path_factory.mktemp("p")))
    yield app
    app.close()


def slow_connect(port: int):
    """A websocket whose socket has a 4 kB receive buffer (the server's sends soon block)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.connect(("127.0.0.1", port))
    return websockets.sync.client.connect(
        f"ws://127.0.0.1:{port}/",
        sock=sock,
        origin=f"http://127.0.0.1:{port}",
        subprotocols=[viser_client.SUBPROTOCOL],
        open_timeout=10,
        max_size=None,
    )


class SeenState:
    """What the browser was last told: camera look-at, and every widget's properties."""

    def __init__(self) -> None:
        self.look_at: np.ndarray | None = None
        self.props: dict[str, dict] = {}

    def read(self, ws, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            try:
                data = ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            if isinstance(data, str):
                continue
            for message in viser_client.decode(data):
                kind = message.get("type")
                if kind == "SetCameraLookAtMessage":
                    self.look_at = np.array(message["look_at"])
                elif kind == "GuiUpdateMessage":
                    self.props.setdefault(message["uuid"], {}).update(message["updates"])


def test_a_stalled_browser_catches_up_with_the_camera_and_the_panels(app):
    with slow_connect(app.port) as ws:
        ws.send(viser_client.encode(viser_client.CAMERA))
        seen = SeenState()
        seen.read(ws, 3.0)  # the scene and some live frames
        assert seen.look_at is not None, "the camera never followed the robot"
        start = app.control.latest.state.base_position.copy()

        # The browser stalls; meanwhile the robot walks and the panels change.
        time.sleep(STALL_SECONDS)
        app.lock.take(7)
        app.change_params(7, stride_length=0.08)
        app.lock.release(7)
        websock = app.server._websock_server
        backlog = max(
            len(state.message_buffer.message_from_id)
            for state in websock._client_state_from_id.values()
        )
        print(f"messages held for the stalled browser: {backlog}")

        seen.read(ws, 4.0)  # it reads again
        robot = app.control.latest.state.base_position
        walked = np.linalg.norm(robot[:2] - start[:2])
        assert walked > 0.5, "the kinematic robot should have walked during the stall"
        # The camera looks at where the robot is now (it moves about 0.24 m/s; a few frames
        # of delay are allowed), not where it was when the browser stalled.
        assert np.linalg.norm(seen.look_at[:2] - robot[:2]) < 0.1
        box = app.panel.boxes["stride_length"]
        assert seen.props[box._impl.uuid]["value"] == box.value == repr(0.08)
        slider = app.panel.handles["stride_length"]
        assert seen.props[slider._impl.uuid]["value"] == pytest.approx(0.08)
        seen_line = seen.props[app._state_md._impl.uuid]["_markdown"].split(" · ")
        server_line = app._state_md.content.split(" · ")
        assert seen_line[0] == server_line[0] == "● **walking**"
        assert seen_line[2] == server_line[2]  # gait and cycle frequency
        seen_t = float(seen_line[1].split()[1])
        assert abs(seen_t - app.control.latest.t) < 0.5  # the newest time, not the stall's
