"""Nobody but the user's own page reaches the robot: origin check, access token, strict port,
and a browser's malformed messages change nothing."""

from __future__ import annotations

import socket
import time
import urllib.error
import urllib.request

import pytest
import viser_client
import websockets.exceptions
from viser import _messages as viser_messages

from gaitlab.app.runner import Runner
from gaitlab.app.web import GaitlabApp
from gaitlab.app.web.access import AccessPolicy, decide, normalize_origin
from gaitlab.app.web.viser_guard import check_port
from gaitlab.backends.kinematic import KinematicBackend
from gaitlab.errors import GaitlabError
from gaitlab.robot.catalog import load_robot
from gaitlab.robot.generator import GaitGenerator
from gaitlab.robot.presets import PresetLibrary

TOKEN = "t0ken-for-the-tests-0123456789"
EVIL = "http://evil.example.com"


def wait_for(condition, timeout=10.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.02)
    return False


# -- the decision, as a pure function -----------------------------------------------------


def loopback(**kw):
    return AccessPolicy.for_server("127.0.0.1", 8080, environ={}, **kw)


def test_loopback_accepts_its_own_page_and_programs_and_refuses_other_sites():
    p = loopback()
    own = {"Host": "127.0.0.1:8080", "Origin": "http://127.0.0.1:8080"}
    assert decide(p, "/", own).allowed
    assert decide(p, "/", {"Host": "localhost:8080", "Origin": "http://localhost:8080"}).allowed
    assert decide(p, "/", {"Host": "[::1]:8080", "Origin": "http://[::1]:8080"}).allowed
    assert decide(p, "/", {"Host": "127.0.0.1:8080"}).allowed  # a program: no Origin
    for origin in (EVIL, "null", "http://127.0.0.1:9999", "https://127.0.0.1:8080", "garbage"):
        d = decide(p, "/", {"Host": "127.0.0.1:8080", "Origin": origin})
        assert not d.allowed and "Origin" in d.reason


def test_dns_rebinding_is_refused_on_loopback():
    """evil.example.com resolving to 127.0.0.1: its Origin matches its Host, neither is ours."""
    p = loopback()
    host = {"Host": "evil.example.com:8080", "Origin": "http://evil.example.com:8080"}
    assert not decide(p, "/", host).allowed
    assert not decide(p, "/", {"Host": "evil.example.com:8080"}).allowed


def test_allowed_origins_are_added_exactly():
    p = loopback(allow_origins=["https://Proxy.Example.org"])
    hdr = {"Host": "127.0.0.1:8080", "Origin": "https://proxy.example.org:443"}
    assert decide(p, "/", hdr).allowed
    hdr["Origin"] = "https://proxy.example.org:8443"
    assert not decide(p, "/", hdr).allowed
    with pytest.raises(GaitlabError, match="origin"):
        loopback(allow_origins=["proxy.example.org"])
    with pytest.raises(GaitlabError, match="path"):
        normalize_origin("http://a.example/path")


def test_off_loopback_a_token_is_required_and_becomes_a_cookie():
    p = AccessPolicy.for_server("0.0.0.0", 8080, environ={})
    assert p.token and len(p.token) >= 16
    lan = {"Host": "192.168.1.5:8080", "Origin": "http://192.168.1.5:8080"}
    assert not decide(p, "/", lan).allowed
    assert not decide(p, "/?token=wrong-token-0000000000", lan).allowed
    first = decide(p, f"/?token={p.token}", {"Host": "192.168.1.5:8080"})
    assert first.allowed and first.set_cookie.startswith(f"{p.cookie_name}={p.token};")
    assert "HttpOnly" in first.set_cookie and "SameSite=Strict" in first.set_cookie
    # The websocket handshake carries the cookie, not the query string.
    with_cookie = {**lan, "Cookie": f"other=1; {p.cookie_name}={p.token}"}
    assert decide(p, "/", with_cookie).allowed
    # Even with the token, another site's page may not open the websocket.
    assert not decide(p, "/", {**with_cookie, "Origin": EVIL}).allowed
    # A cookie for another gaitlab on another port is not this one's.
    assert not decide(p, "/", {**lan, "Cookie": f"gaitlab_token_9090={p.token}"}).allowed


def test_the_token_comes_from_the_environment_or_is_new_each_time():
    env = {"GAITLAB_TOKEN": TOKEN}
    assert AccessPolicy.for_server("0.0.0.0", 1, environ=env).token == TOKEN
    assert AccessPolicy.for_server("127.0.0.1", 1, environ=env).token == TOKEN  # opt in
    a, b = (AccessPolicy.for_server("10.0.0.2", 1, environ={}).token for _ in range(2))
    assert a != b
    with pytest.raises(GaitlabError, match="16-128"):
        AccessPolicy.for_server("0.0.0.0", 1, environ={"GAITLAB_TOKEN": "short"})


# -- against the running server -------------------------------------------------------------


def make_app(tmp_path, **kw):
    model = load_robot("a1")
    runner = Runner(GaitGenerator(model), KinematicBackend(model))
    return GaitlabApp(runner, presets=PresetLibrary(user_dir=tmp_path / "presets"), **kw)


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    app = make_app(tmp_path_factory.mktemp("access"), port=0)
    yield app
    app.close()


def ws_connect(app, origin, *, headers=None):
    return viser_client.connect(app.port, origin, headers=headers)


def http_get(url, headers=None):
    req = urllib.request.Request(url, headers=headers or {})
    with urllib.request.urlopen(req, timeout=10) as resp:
        return resp.status, dict(resp.headers), resp.read()


def test_a_foreign_origin_cannot_open_the_websocket_but_the_page_can(app):
    with pytest.raises(websockets.exceptions.InvalidStatus) as refused:
        ws_connect(app, EVIL)
    assert refused.value.response.status_code == 403
    with ws_connect(app, f"http://127.0.0.1:{app.port}") as ws:
        ws.ping().wait(5)
    status, headers, body = http_get(app.url)
    assert status == 200 and b"<html" in body.lower()
    assert headers["X-Frame-Options"] == "DENY"


def test_the_robot_does_not_move_for_a_foreign_page(app):
    """The reproduction of issue 8: a foreign page sets the stride and presses Run."""
    before = app.params
    browser = viser_client.Browser(app)  # the page's own widgets exist
    try:
        uuid = browser.panel.handles["stride_length"]._impl.uuid
        with pytest.raises(websockets.exceptions.InvalidStatus), ws_connect(app, EVIL) as ws:
            ws.send(viser_client.encode(viser_messages.GuiUpdateMessage(uuid, {"value": 0.1})))
    finally:
        browser.close()
    assert app.params == before


def test_off_loopback_the_page_and_websocket_need_the_token(tmp_path):
    app = make_app(tmp_path, host="0.0.0.0", port=0)
    try:
        assert app.access.token and f"token={app.access.token}" in app.url
        assert any(a.endswith(f":{app.port}") for a in app.bound_addresses())
        bare = f"http://127.0.0.1:{app.port}/"
        with pytest.raises(urllib.error.HTTPError) as refused:
            http_get(bare)
        assert refused.value.code == 403
        status, headers, _ = http_get(app.url)
        assert status == 200 and headers["Set-Cookie"].startswith(app.access.cookie_name)
        own = f"http://127.0.0.1:{app.port}"
        with pytest.raises(websockets.exceptions.InvalidStatus):
            ws_connect(app, own)  # no token, no cookie
        cookie = {"Cookie": f"{app.access.cookie_name}={app.access.token}"}
        with ws_connect(app, own, headers=cookie) as ws:
            ws.ping().wait(5)
        with pytest.raises(websockets.exceptions.InvalidStatus):
            ws_connect(app, EVIL, headers=cookie)
    finally:
        app.close()


def test_a_port_in_use_is_an_error_not_a_silent_move(tmp_path):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        with pytest.raises(GaitlabError, match=f"port {port} on 127.0.0.1 is in use"):
            check_port("127.0.0.1", port)
        with pytest.raises(GaitlabError, match="in use"):
            make_app(tmp_path, port=port)
    assert check_port("127.0.0.1", 0) > 0


# -- malformed messages from an allowed browser ----------------------------------------------


@pytest.mark.parametrize("bad", ["abc", [1, 2], {"x": 1}, None])
def test_a_malformed_slider_value_changes_nothing_and_says_why(app, bad, caplog):
    browser = viser_client.Browser(app)  # a page with its own widgets sends the bad value
    try:
        handle = browser.panel.handles["stride_length"]
        before_value, before_params = handle.value, app.params
        browser.ws.send(
            viser_client.encode(viser_messages.GuiUpdateMessage(handle._impl.uuid, {"value": bad}))
        )
        assert wait_for(lambda: "malformed GuiUpdateMessage" in app.last_error)
    finally:
        browser.close()
    assert handle.value == before_value and app.params == before_params
    app.last_error = ""
    assert not [r for r in caplog.records if r.exc_info], "a traceback was logged"


def test_an_oversize_upload_is_refused_at_its_first_message(app):
    browser = viser_client.Browser(app)  # a page with its own upload button
    uuid = browser.presets.upload._impl.uuid
    browser.close()
    start = viser_messages.FileTransferStartUpload(
        source_component_uuid=uuid,
        transfer_uuid="t-1",
        filename="huge.json",
        mime_type="application/json",
        part_count=1600,
        size_bytes=100 * 1024 * 1024,
    )
    with ws_connect(app, f"http://127.0.0.1:{app.port}") as ws:
        ws.send(viser_client.encode(start))
        assert wait_for(lambda: "upload refused" in app.last_error)
    assert "huge.json" in app.last_error and "104857600 bytes" in app.last_error
    assert "t-1" not in app.server.gui._current_file_upload_states  # nothing buffered
    app.last_error = ""


@pytest.mark.slow
def test_a_real_browser_gets_in_with_the_printed_token_url(tmp_path):
    """The whole token path in Chromium: /?token=... sets the cookie, the websocket carries it."""
    import os

    from gaitlab.app.web.browser import CHROMIUM, headless_page

    pytest.importorskip("playwright.sync_api")
    if not os.path.exists(CHROMIUM):
        pytest.skip("Debian chromium is not installed")
    app = make_app(tmp_path, host="0.0.0.0", port=0)
    try:
        with headless_page(app, timeout=90.0) as page:  # returns once the browser connected
            assert app.server.get_clients()
            cookies = {c["name"]: c for c in page.context.cookies()}
            cookie = cookies[app.access.cookie_name]
            assert cookie["httpOnly"] and cookie["sameSite"] == "Strict"
    finally:
        app.close()
