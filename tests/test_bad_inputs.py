"""Every kind of bad input, in one table: each ends with one clear message and changes nothing.

The rows: command-line values and files (presets, URDFs, output paths), serial frames and a
browser's websocket messages. A row is clean when the command exits 2 with exactly one line
``gaitlab: error: ...`` naming the problem and no traceback, no file outside what the user
named is created and a file the user named is left as it was; a frame or message is dropped,
counted or answered, and what follows still works. ``len(ROWS)`` is the figure reported as
``bad_inputs_tried``.
"""

from __future__ import annotations

import contextlib
import os
import socket
import stat
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest

import gaitlab.serial as p
from gaitlab.app.cli import main

GOOD_PRESET = (
    '{"schema": "gaitlab-preset", "version": 1, "name": "ok", "params": {"stride_length": 0.05}}'
)


@dataclass(frozen=True)
class Row:
    """One bad input: ``make(tmp)`` prepares files and returns the argv; ``needle`` must be in
    the message; ``untouched`` are files (relative to tmp) whose bytes must not change."""

    name: str
    make: Callable[[Path], list[str]]
    needle: str
    untouched: tuple[str, ...] = ()


def _preset(text: str | bytes) -> Callable[[Path], list[str]]:
    def make(tmp: Path) -> list[str]:
        f = tmp / "bad.json"
        f.write_bytes(text if isinstance(text, bytes) else text.encode())
        return ["trace", "--preset", str(f), "--seconds", "0.1", "--out", str(tmp / "o.csv")]

    return make


def _preset_doc(params: str) -> str:
    return f'{{"schema": "gaitlab-preset", "version": 1, "name": "x", "params": {params}}}'


def _special_preset(kind: str) -> Callable[[Path], list[str]]:
    def make(tmp: Path) -> list[str]:
        f = tmp / "special.json"
        if kind == "fifo":
            os.mkfifo(f)
        elif kind == "zero":
            f.symlink_to("/dev/zero")
        else:
            f.mkdir()
        return ["trace", "--preset", str(f), "--seconds", "0.1", "--out", str(tmp / "o.csv")]

    return make


def _trace_out(target: str) -> Callable[[Path], list[str]]:
    def make(tmp: Path) -> list[str]:
        out = target.replace("TMP", str(tmp))
        if target == "TMP/fifo.csv":
            os.mkfifo(out)
        if target == "TMP/dir.csv":
            os.mkdir(out)
        if target == "TMP/full":
            # A device node of our own (the same device as /dev/full): a regression must not
            # be able to replace the machine's /dev/full with a file, as the old code did.
            try:
                os.mknod(out, 0o666 | stat.S_IFCHR, os.makedev(1, 7))
            except PermissionError:
                pytest.skip("creating a device node needs root")
        if target == "TMP/link.csv":
            os.mkfifo(tmp / "fifo_target")
            Path(out).symlink_to(tmp / "fifo_target")
        return ["trace", "--seconds", "0.1", "--out", out]

    return make


def _urdf(text: str) -> Callable[[Path], list[str]]:
    def make(tmp: Path) -> list[str]:
        f = tmp / "robot.urdf"
        f.write_text(text)
        return ["trace", "--robot", str(f), "--seconds", "0.1", "--out", str(tmp / "o.csv")]

    return make


def _argv(*args: str) -> Callable[[Path], list[str]]:
    return lambda tmp: [a.replace("TMP", str(tmp)) for a in args]


def _serve_on_busy_port(tmp: Path) -> list[str]:
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen()
    _OPEN_SOCKETS.append(sock)
    return ["serve", "--backend", "kinematic", "--port", str(sock.getsockname()[1])]


_OPEN_SOCKETS: list[socket.socket] = []

ROWS = [
    # presets
    Row("preset-not-json", _preset("{not json"), "not valid JSON"),
    Row("preset-top-level-array", _preset("[1, 2]"), "JSON object"),
    Row("preset-nested-30000", _preset("[" * 30000 + "]" * 30000), "nested"),
    Row("preset-int-400-digits", _preset(_preset_doc('{"beta": 1%s}' % ("0" * 400))), "digits"),
    Row("preset-int-5000-digits", _preset(_preset_doc('{"beta": 1%s}' % ("0" * 5000))), "digits"),
    Row("preset-float-overflow", _preset(_preset_doc('{"beta": 1e400}')), "too large"),
    Row("preset-nan", _preset(_preset_doc('{"beta": NaN}')), "NaN"),
    Row("preset-out-of-range", _preset(_preset_doc('{"beta": 99.0}')), "beta"),
    Row("preset-wrong-type", _preset(_preset_doc('{"stride_length": "long"}')), "stride_length"),
    Row("preset-unknown-param", _preset(_preset_doc('{"bogus": 1}')), "bogus"),
    Row("preset-not-utf8", _preset(b"\xff\xfe"), "UTF-8"),
    Row("preset-too-large", _preset(" " * (70 * 1024) + GOOD_PRESET), "too large"),
    Row(
        "preset-name-newline",
        _preset(GOOD_PRESET.replace('"ok"', '"ok\\n"')),
        "preset name",
    ),
    Row("preset-fifo", _special_preset("fifo"), "FIFO"),
    Row("preset-symlink-dev-zero", _special_preset("zero"), "character device"),
    Row("preset-directory", _special_preset("dir"), "directory"),
    Row(
        "preset-unknown-name", _argv("trace", "--preset", "nosuch", "--out", "TMP/o.csv"), "nosuch"
    ),
    # command-line values
    Row("set-not-a-number", _argv("trace", "--set", "beta=abc", "--out", "TMP/o.csv"), "beta"),
    Row("set-out-of-range", _argv("trace", "--set", "beta=99", "--out", "TMP/o.csv"), "beta"),
    Row("set-unknown", _argv("trace", "--set", "nosuch=1", "--out", "TMP/o.csv"), "nosuch"),
    Row("set-no-equals", _argv("trace", "--set", "beta", "--out", "TMP/o.csv"), "NAME=VALUE"),
    Row("seconds-negative", _argv("trace", "--seconds", "-1", "--out", "TMP/o.csv"), "positive"),
    Row("port-out-of-range", _argv("serve", "--backend", "kinematic", "--port", "70000"), "port"),
    Row("port-in-use", _serve_on_busy_port, "in use"),
    Row(
        "origin-malformed",
        _argv("serve", "--backend", "kinematic", "--port", "0", "--allow-origin", "evil"),
        "origin",
    ),
    # output paths
    Row("out-device-node", _trace_out("TMP/full"), "character device", ("full",)),
    Row("out-fifo", _trace_out("TMP/fifo.csv"), "FIFO", ("fifo.csv",)),
    Row("out-directory", _trace_out("TMP/dir.csv"), "directory"),
    Row("out-symlink-to-fifo", _trace_out("TMP/link.csv"), "FIFO"),
    Row("out-missing-directory", _trace_out("TMP/missing/o.csv"), "does not exist"),
    Row("out-sys", _trace_out("/sys/x.csv"), "/sys/x.csv"),
    Row("out-proc-missing", _trace_out("/proc/nonexistent/x.csv"), "/proc/nonexistent"),
    # robots
    Row(
        "urdf-missing-file",
        _argv("trace", "--robot", "TMP/none.urdf", "--out", "TMP/o.csv"),
        "none.urdf",
    ),
    Row("urdf-not-xml", _urdf("this is not xml"), "robot.urdf"),
    Row("urdf-no-legs", _urdf('<robot name="r"><link name="base"/></robot>'), "robot.urdf"),
    Row("robot-unknown-name", _argv("trace", "--robot", "nosuch", "--out", "TMP/o.csv"), "nosuch"),
]


def _files(tmp: Path) -> dict[str, bytes | None]:
    out: dict[str, bytes | None] = {}
    for f in sorted(tmp.rglob("*")):
        rel = str(f.relative_to(tmp))
        if f.is_symlink() or not f.is_file():
            out[rel] = None  # exists, not a regular file (FIFO, dir, link): must stay
        else:
            out[rel] = f.read_bytes()
    return out


@pytest.mark.parametrize("row", ROWS, ids=[r.name for r in ROWS])
def test_bad_command_line_input_is_one_line_exit_2_and_changes_nothing(row, tmp_path, capsys):
    tmp = tmp_path / "work"
    tmp.mkdir()
    argv = row.make(tmp)
    before = _files(tmp)
    try:
        code = main(argv)
    finally:
        while _OPEN_SOCKETS:
            _OPEN_SOCKETS.pop().close()
    out, err = capsys.readouterr()
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2, f"exit {code}; stderr: {err!r}"
    assert len(lines) == 1 and lines[0].startswith("gaitlab: error: "), err
    assert row.needle.lower() in lines[0].lower(), lines[0]
    assert "Traceback" not in out + err
    assert _files(tmp) == before, "a file was created, replaced or removed"


# -- serial frames ---------------------------------------------------------------------------


def _frame(body: bytes, *, crc_delta: int = 0) -> bytes:
    crc = (p.crc16_ccitt_false(body) + crc_delta) & 0xFFFF
    return b"\x00" + p.cobs_encode(body + struct.pack("<H", crc)) + b"\x00"


FRAMES = {
    "bad-crc": _frame(p.HEADER.pack(p.Arm.TYPE, 1), crc_delta=1),
    "truncated": _frame(p.HEADER.pack(p.Arm.TYPE, 1))[:-3] + b"\x00",
    "oversize": b"\x00" + b"\x01" * 5000 + b"\x00",
    "garbage": bytes(range(1, 256)) * 4 + b"\x00",
    "unknown-type": _frame(p.HEADER.pack(0x7E, 3)),
    "empty": b"\x00\x00\x00",
}


@pytest.mark.parametrize("name", sorted(FRAMES))
def test_a_corrupt_serial_frame_is_dropped_and_the_link_resynchronises(name):
    decoder = p.FrameDecoder(on_reject=lambda _: None)
    good = p.encode_frame(p.Arm(), 9)
    assert decoder.feed(FRAMES[name]) == []
    assert decoder.feed(good) == [p.Arm()]


# -- a browser's websocket messages ------------------------------------------------------------

MESSAGES = ["abc", [1, 2], {"x": 1}, None, "nan"]


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    from gaitlab.app.runner import Runner
    from gaitlab.app.web import GaitlabApp
    from gaitlab.backends.kinematic import KinematicBackend
    from gaitlab.robot.catalog import load_robot
    from gaitlab.robot.generator import GaitGenerator
    from gaitlab.robot.presets import PresetLibrary

    model = load_robot("a1")
    runner = Runner(GaitGenerator(model), KinematicBackend(model))
    library = PresetLibrary(user_dir=tmp_path_factory.mktemp("presets"))
    app = GaitlabApp(runner, port=0, presets=library)
    yield app
    app.close()


@pytest.mark.parametrize("value", MESSAGES, ids=[repr(v) for v in MESSAGES])
def test_a_malformed_widget_value_changes_nothing(app, value):
    import viser_client
    from viser import _messages as viser_messages

    before = app.params
    browser = viser_client.Browser(app)  # a page with its own widgets sends the bad value
    handle = browser.panel.handles["beta"]
    shown = handle.value
    with contextlib.closing(browser):
        ws = browser.ws
        deadline = time.monotonic() + 10
        app.last_error = ""
        ws.send(
            viser_client.encode(
                viser_messages.GuiUpdateMessage(handle._impl.uuid, {"value": value})
            )
        )
        # viser casts "nan" to a float, which gaitlab refuses and puts back: wait for that
        # while the browser is still there to be told.
        while not (app.last_error and handle.value == shown) and time.monotonic() < deadline:
            time.sleep(0.02)
    assert app.last_error, "nothing told the browser its value was refused"
    assert app.params == before
    assert handle.value == shown
