"""The few places where gaitlab reaches into viser 1.1's server, all in this one module.

viser has no public hook for any of these, so each is done here, small and documented, and
checked by tests against the installed viser (a viser that changes them fails loudly at start-up,
never silently unguarded):

1. **Request check** (:func:`serve_guarded`). viser 1.1 starts its server with
   ``websockets.asyncio.server.serve(..., process_request=viser_http_server)`` and passes no
   ``origins=`` nor any check of its own. The module ``viser.infra._infra`` refers to that
   function through its global name ``websockets``; gaitlab gives that one module a stand-in
   namespace whose ``asyncio.server.serve`` puts :func:`gaitlab.app.web.access.decide` in front
   of viser's own ``process_request``. Nothing else in the process is touched. Policies are
   registered per port before the server starts; a request on a port without a policy is
   refused (fail closed).
2. **Incoming messages** (:func:`protect_messages`). A malformed widget value sent over the
   websocket (``'abc'`` for a slider) made viser's dispatch raise inside an asyncio task: a
   traceback in the log and no word to the browser. The server's dispatch method is wrapped so
   that a vetoed or failing message changes nothing, logs one line and tells that browser why.
   Uploads larger than the limit are refused from their first message (viser would otherwise
   buffer all of the file before anyone could look at it).
3. **Message events** (:func:`install`). viser's message buffer wakes its sender with
   ``asyncio.Event.set()`` called from whatever thread queued the message (the render thread,
   a callback's pool thread), as well as through ``call_soon_threadsafe``. ``Event.set`` is not
   thread-safe: it iterates the event's waiters while the event loop adds and removes them,
   which raised "RuntimeError: deque mutated during iteration" from gaitlab's render thread
   during page loads (seen in a 5-minute soak). The buffers' events are replaced by one that
   ignores ``set()`` off the event loop's thread; the ``call_soon_threadsafe`` wake-up viser
   schedules right after (or at the end of an atomic block) still wakes the sender.
4. **The upload notice** (:func:`hide_upload_notice`). viser's page announces every finished
   upload with "File uploaded successfully", also beside gaitlab's rejection of the file; the
   notice is closed by its id, from the transfer uuid recorded in (2).
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import inspect
import io
import logging
import socket
import threading
import types
from collections.abc import Callable
from typing import Any

import viser
import viser.infra._async_message_buffer as _viser_buffer
import viser.infra._infra as _viser_infra
from viser import _messages as viser_messages
from websockets.datastructures import Headers
from websockets.http11 import Response

from gaitlab.app.web.access import SECURITY_HEADERS, AccessPolicy, decide
from gaitlab.errors import GaitlabError

__all__ = [
    "bound_addresses",
    "check_port",
    "hide_upload_notice",
    "install",
    "policy_of",
    "protect_messages",
    "refusals",
    "start_server",
]

log = logging.getLogger(__name__)

_lock = threading.Lock()
_policies: dict[int, AccessPolicy] = {}
_uploads: dict[tuple[int, int, str], str] = {}
"""(server id, client id, upload button uuid) -> transfer uuid of that button's newest upload."""
_refusals: dict[int, int] = {}
_serving: dict[int, Any] = {}


def register_policy(policy: AccessPolicy) -> None:
    """Guard ``policy.port`` with ``policy`` (before the server on it starts)."""
    install()
    with _lock:
        _policies[policy.port] = policy
        _refusals[policy.port] = 0


def unregister_policy(port: int) -> None:
    with _lock:
        _policies.pop(port, None)
        _serving.pop(port, None)


def policy_of(port: int) -> AccessPolicy:
    """The policy guarding ``port``."""
    with _lock:
        return _policies[port]


def refusals(port: int) -> int:
    """Requests refused on ``port`` so far."""
    with _lock:
        return _refusals.get(port, 0)


def _text_response(status: int, reason: str, body: str) -> Response:
    headers = Headers({"Content-Type": "text/plain; charset=utf-8", **SECURITY_HEADERS})
    payload = body.encode()
    headers["Content-Length"] = str(len(payload))
    return Response(status, reason, headers, payload)


def _guard_process_request(inner: Callable[..., Any] | None) -> Callable[..., Any]:
    async def process_request(connection: Any, request: Any) -> Response | None:
        port = connection.local_address[1]
        with _lock:
            policy = _policies.get(port)
        if policy is None:
            return _text_response(503, "Service Unavailable", "gaitlab: not ready\n")
        decision = decide(policy, request.path, request.headers)
        if not decision.allowed:
            with _lock:
                _refusals[port] = _refusals.get(port, 0) + 1
            log.warning(
                "refused a request from %s: %s", connection.remote_address[0], decision.reason
            )
            return _text_response(403, "Forbidden", f"gaitlab: {decision.reason}\n")
        response = inner(connection, request) if inner is not None else None
        if inspect.isawaitable(response):
            response = await response
        if response is not None:
            for name, value in SECURITY_HEADERS.items():
                response.headers[name] = value
            if decision.set_cookie is not None:
                response.headers["Set-Cookie"] = decision.set_cookie
        return response

    return process_request


def serve_guarded(
    handler: Any,
    host: str | None = None,
    port: int | None = None,
    *,
    process_request: Callable[..., Any] | None = None,
    **kwargs: Any,
) -> Any:
    """``websockets.asyncio.server.serve`` with gaitlab's request check in front."""
    import websockets.asyncio.server

    serving = websockets.asyncio.server.serve(
        handler, host, port, process_request=_guard_process_request(process_request), **kwargs
    )
    with _lock:
        _serving[int(port or 0)] = serving
    return serving


def bound_addresses(port: int) -> list[str]:
    """The addresses the server on ``port`` listens on (``host:port``), as the OS reports."""
    with _lock:
        serving = _serving.get(port)
    server = getattr(serving, "server", None)
    out = []
    for sock in getattr(server, "sockets", None) or ():
        host, bound_port = sock.getsockname()[:2]
        out.append(f"[{host}]:{bound_port}" if ":" in host else f"{host}:{bound_port}")
    return out


class _Namespace(types.SimpleNamespace):
    """A module stand-in: the given attributes, everything else from ``real``."""

    def __init__(self, real: Any, **overrides: Any) -> None:
        super().__init__(**overrides)
        object.__setattr__(self, "_real", real)

    def __getattr__(self, name: str) -> Any:
        return getattr(object.__getattribute__(self, "_real"), name)


class _LoopThreadEvent(asyncio.Event):
    """An ``asyncio.Event`` whose ``set()`` acts only on its event loop's thread."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        super().__init__()
        self._owner = loop

    def set(self) -> None:
        try:
            running = asyncio.get_running_loop()
        except RuntimeError:
            running = None
        if running is self._owner:
            super().set()
        # Elsewhere: do nothing here; viser also schedules set() with call_soon_threadsafe.


def _patch_message_buffers() -> None:
    buffer_class = _viser_buffer.AsyncMessageBuffer
    if getattr(buffer_class, "_gaitlab_patched", False):
        return
    source = inspect.getsource(buffer_class.push)
    if "call_soon_threadsafe(self.message_event.set)" not in source:
        raise GaitlabError(
            f"viser {viser.__version__} wakes its message buffers in a way gaitlab does not "
            "know; install viser 1.1 (pip install 'viser>=1.1,<1.2')"
        )
    original_init = buffer_class.__init__

    def __init__(self: Any, *args: Any, **kwargs: Any) -> None:
        original_init(self, *args, **kwargs)
        self.message_event = _LoopThreadEvent(self.event_loop)

    buffer_class.__init__ = __init__
    buffer_class._gaitlab_patched = True


def install() -> None:
    """Put the request check into viser's server start and make its message events safe to
    set from other threads (idempotent).

    Raises:
        GaitlabError: this viser does not start its server the way 1.1 does, so the page could
            not be protected.
    """
    _patch_message_buffers()
    real = getattr(_viser_infra, "websockets", None)
    if isinstance(real, _Namespace):
        return
    source = inspect.getsource(_viser_infra.WebsockServer._background_worker)
    if real is None or "websockets.asyncio.server.serve(" not in source:
        raise GaitlabError(
            f"viser {viser.__version__} starts its server in a way gaitlab cannot guard; "
            "install viser 1.1 (pip install 'viser>=1.1,<1.2')"
        )
    server_ns = _Namespace(real.asyncio.server, serve=serve_guarded)
    _viser_infra.websockets = _Namespace(real, asyncio=_Namespace(real.asyncio, server=server_ns))


# -- incoming messages ----------------------------------------------------------------------

Notify = Callable[[int, str], None]
"""``notify(client_id, message)``: tell one browser why its message was dropped."""


def protect_messages(server: viser.ViserServer, *, max_upload_bytes: int, notify: Notify) -> None:
    """Wrap ``server``'s message dispatch (server-wide and per-browser GUI): vet uploads by
    size, and turn any exception a malformed message raises into one log line and a note to
    that browser. Nothing the message would have changed is changed."""
    websock = server._websock_server

    def vet(client_id: int, message: Any) -> str | None:
        if isinstance(message, viser_messages.FileTransferStartUpload):
            with _lock:
                _uploads[(id(server), client_id, message.source_component_uuid)] = (
                    message.transfer_uuid
                )
        if (
            isinstance(message, viser_messages.FileTransferStartUpload)
            and message.size_bytes > max_upload_bytes
        ):
            return (
                f"upload refused: {message.filename!r} is {message.size_bytes} bytes, "
                f"at most {max_upload_bytes} are accepted"
            )
        return None

    def wrap(dispatch: Callable[..., Any]) -> Callable[..., Any]:
        async def guarded(client_id: int, message: Any) -> None:
            reason = vet(client_id, message)
            if reason is None:
                try:
                    result = dispatch(client_id, message)
                    if inspect.isawaitable(result):
                        await result
                    return
                except Exception as exc:  # a browser's bad message must not raise in viser
                    kind = type(message).__name__
                    reason = f"ignored a malformed {kind} ({type(exc).__name__}: {exc})"
            log.warning("browser #%s: %s", client_id, reason)
            notify(client_id, reason)

        return guarded

    websock._handle_incoming_message = wrap(websock._handle_incoming_message)

    def on_connection(connection: Any) -> None:
        # Runs before viser starts reading this connection's messages.
        connection._handle_incoming_message = wrap(connection._handle_incoming_message)

    websock.on_client_connect(on_connection)


def hide_upload_notice(server: viser.ViserServer, client: viser.ClientHandle, button: Any) -> None:
    """Close the "File uploaded successfully" notice viser's page shows for the newest upload
    of ``button`` (an upload button handle) in ``client``'s browser.

    The page names that notice ``"upload-" + transfer uuid`` (viser 1.1, ``UploadButton.tsx``)
    and the transfer uuid comes with the upload's first message, which
    :func:`protect_messages` records. Used when gaitlab rejects the file: the rejection is then
    the only word the user sees about it.
    """
    with _lock:
        transfer = _uploads.pop((id(server), client.client_id, button._impl.uuid), None)
    if transfer is not None:
        client._websock_connection.queue_message(
            viser_messages.RemoveNotificationMessage(uuid=f"upload-{transfer}")
        )


# -- starting a guarded server --------------------------------------------------------------


def check_port(host: str, port: int) -> int:
    """The port to serve on: ``port`` if it is free on ``host``, a free one for ``port`` 0.

    viser would silently move to the next port when the requested one is busy; gaitlab says so
    instead, since the user (or a bookmark) expects the robot at the address they asked for.

    Raises:
        GaitlabError: the port is in use, or ``host`` cannot be bound.
    """
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as sock:
        # As asyncio's server does: a port in TIME_WAIT from a previous run counts as free.
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((host, port))
        except OSError as exc:
            where = f"{host or 'all interfaces'}"
            if exc.errno == errno.EADDRINUSE:
                raise GaitlabError(
                    f"port {port} on {where} is in use (another gaitlab?): stop it, or choose "
                    "another --port (--port 0 picks a free one)"
                ) from None
            raise GaitlabError(f"cannot serve on {where} port {port}: {exc.strerror}") from None
        return int(sock.getsockname()[1])


def start_server(
    host: str,
    port: int,
    *,
    make_policy: Callable[[int], AccessPolicy],
    max_upload_bytes: int,
    notify: Notify,
    label: str = "gaitlab",
) -> viser.ViserServer:
    """A viser server on exactly ``host:port`` (a free port for 0), with the request check of
    ``make_policy(port)`` and guarded message dispatch.

    Raises:
        GaitlabError: the port is in use, or the page could not be protected.
    """
    install()
    chosen = check_port(host, port)
    register_policy(make_policy(chosen))
    try:
        # viser prints a banner with its own URLs (without the token, "localhost" for all
        # interfaces); gaitlab prints the addresses that work instead.
        with contextlib.redirect_stdout(io.StringIO()):
            server = viser.ViserServer(host=host, port=chosen, label=label, verbose=False)
    except BaseException:
        unregister_policy(chosen)
        raise
    if server.get_port() != chosen:  # taken between the check and the bind
        server.stop()
        unregister_policy(chosen)
        raise GaitlabError(f"port {chosen} was taken while the server started; try again")
    protect_messages(server, max_upload_bytes=max_upload_bytes, notify=notify)
    return server
