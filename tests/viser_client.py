"""A minimal viser client for tests: a websocket that speaks viser's messages, no browser."""

from __future__ import annotations

import msgspec
import viser
import websockets.sync.client
from viser import _messages as viser_messages

SUBPROTOCOL = f"viser-v{viser.__version__}"
CAMERA = viser_messages.ViewerCameraMessage(
    wxyz=(1.0, 0.0, 0.0, 0.0),
    position=(0.6, -0.8, 0.5),
    fov=1.0,
    near=0.01,
    far=100.0,
    image_height=800,
    image_width=1280,
    look_at=(0.0, 0.0, 0.15),
    up_direction=(0.0, 0.0, 1.0),
)
"""The first message a browser sends; viser counts a client as connected after it."""


def encode(message) -> bytes:
    return msgspec.msgpack.encode(message.as_serializable_dict())


def connect(port: int, origin: str | None, *, headers=None):
    """A websocket to the app on ``port`` with this ``Origin`` (None: like a program)."""
    return websockets.sync.client.connect(
        f"ws://127.0.0.1:{port}/",
        origin=origin,
        subprotocols=[SUBPROTOCOL],
        additional_headers=headers,
        open_timeout=10,
        max_size=None,  # the scene (meshes) comes in one large message
    )


def decode(data: bytes) -> list[dict]:
    """The messages in one server -> browser websocket frame (viser 1.1's wire format: sizes,
    a zstd-compressed msgpack document with the messages, then raw array buffers)."""
    import zstandard

    inner_size = int.from_bytes(data[0:8], "little")
    compressed_size = int.from_bytes(data[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(
        data[16 : 16 + compressed_size], max_output_size=inner_size
    )
    return list(msgspec.msgpack.decode(inner)["messages"])


class Browser:
    """A connected "browser" (camera sent, so viser counts it) whose messages are read and
    dropped in a thread, as a page would; ``client_id`` is the app's id for it."""

    def __init__(self, app, *, timeout: float = 20.0) -> None:
        import threading
        import time

        before = set(app.panels)
        self.ws = connect(app.port, f"http://127.0.0.1:{app.port}")
        self.ws.send(encode(CAMERA))
        self._stop = threading.Event()
        self._reader = threading.Thread(target=self._drain, daemon=True)
        self._reader.start()
        deadline = time.monotonic() + timeout
        while True:
            new = set(app.panels) - before
            if new:
                self.client_id = max(new)
                self.panel = app.panels[self.client_id]
                self.drive = app.drives[self.client_id]
                self.presets = app.preset_forms[self.client_id]
                return
            if time.monotonic() > deadline:
                raise AssertionError("the app did not see the browser connect")
            time.sleep(0.01)

    def send_update(self, handle, value) -> None:
        """What the page sends when the user moves ``handle`` (one of its own widgets) to
        ``value``."""
        self.ws.send(encode(viser_messages.GuiUpdateMessage(handle._impl.uuid, {"value": value})))

    def _drain(self) -> None:
        while not self._stop.is_set():
            try:
                self.ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            except Exception:  # closed
                return

    def close(self) -> None:
        self._stop.set()
        self.ws.close()
        self._reader.join(timeout=2.0)
