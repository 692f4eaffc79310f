"""Who may open the page and its websocket: an origin check and, off loopback, an access token.

The page drives a physical robot, so no other web page and no other network user may reach it:

- **Origin.** A browser sends an ``Origin`` header with every websocket handshake. It must be
  one of the server's own origins: ``http://127.0.0.1:PORT``, ``http://localhost:PORT``,
  ``http://[::1]:PORT`` and those given with ``--allow-origin``. The list is fixed at start-up
  and never derived from the request's ``Host`` header, which a DNS-rebinding page controls.
  A handshake without ``Origin`` comes from a program, not from a web page, and passes this
  check (it still needs the token where one is required).
- **Token.** When the server binds to anything but loopback, every request needs the access
  token printed at start-up: in the URL (``/?token=...``) the first time, after which the page
  is given an ``HttpOnly``, ``SameSite=Strict`` cookie that the browser sends with the
  websocket handshake (viser's client opens the websocket without the page's query string).
  With a valid token, the page's own address (``Origin`` equal to ``http://`` + ``Host``) is
  also an allowed origin, so a tablet on the LAN can use the machine's address.
- **Host.** On loopback the ``Host`` header must name a loopback address or an allowed origin
  (a DNS-rebinding page is refused before it gets the page).

This module is pure (no viser, no sockets): :func:`decide` maps a request's path and headers
to an :class:`AccessDecision`. :mod:`gaitlab.app.web.viser_guard` applies it to viser's server.
"""

from __future__ import annotations

import hmac
import ipaddress
import os
import re
import secrets
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from http.cookies import CookieError, SimpleCookie
from urllib.parse import parse_qs, urlsplit

from gaitlab.errors import GaitlabError

__all__ = [
    "TOKEN_ENV",
    "AccessDecision",
    "AccessPolicy",
    "decide",
    "is_loopback_host",
    "normalize_origin",
]

TOKEN_ENV = "GAITLAB_TOKEN"
"""Environment variable that fixes the access token (default: a new random one per start)."""
_TOKEN_RE = re.compile(r"[A-Za-z0-9_-]{16,128}")
TOKEN_QUERY = "token"
"""Query parameter that carries the token in the URL."""
LOOPBACK_NAMES = ("127.0.0.1", "localhost", "[::1]")
"""Host names (as they appear in an origin) that mean this machine."""
SECURITY_HEADERS: dict[str, str] = {
    # The page must not be framed by another site (clickjacking the e-stop or Run).
    "X-Frame-Options": "DENY",
    "Content-Security-Policy": "frame-ancestors 'none'",
    # The token in the URL must not leak to other sites through the Referer header.
    "Referrer-Policy": "no-referrer",
}
"""Headers added to every page the server answers with."""


def is_loopback_host(host: str) -> bool:
    """True if binding to ``host`` keeps the server on this machine ('' and 0.0.0.0 do not)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def normalize_origin(origin: str) -> str:
    """``scheme://host:port`` in lower case with the port written out.

    Raises:
        GaitlabError: not an http(s) origin.
    """
    parts = urlsplit(origin.strip())
    if parts.scheme not in ("http", "https") or not parts.hostname:
        raise GaitlabError(f"origin {origin!r}: expected http://HOST:PORT or https://HOST:PORT")
    if parts.path not in ("", "/") or parts.query or parts.fragment:
        raise GaitlabError(f"origin {origin!r}: an origin has no path, query or fragment")
    try:
        port = parts.port or (443 if parts.scheme == "https" else 80)
    except ValueError:
        raise GaitlabError(f"origin {origin!r}: bad port") from None
    host = parts.hostname.lower()
    if ":" in host:  # IPv6 literal
        host = f"[{host}]"
    return f"{parts.scheme}://{host}:{port}"


def _same_origin_of_host(host_header: str) -> str | None:
    try:
        return normalize_origin(f"http://{host_header}")
    except GaitlabError:
        return None


@dataclass(frozen=True)
class AccessPolicy:
    """What the server accepts. Build it with :meth:`for_server`."""

    port: int
    """The port the server listens on."""
    token: str | None
    """Required access token, or None (loopback without a token)."""
    allowed_origins: frozenset[str] = field(default_factory=frozenset)
    """Normalised origins that may open the websocket (loopback ones included)."""

    @classmethod
    def for_server(
        cls,
        host: str,
        port: int,
        *,
        allow_origins: Iterable[str] = (),
        token: str | None = None,
        environ: Mapping[str, str] = os.environ,
    ) -> AccessPolicy:
        """The policy for a server bound to ``host:port``.

        A token is required off loopback: ``token``, else ``$GAITLAB_TOKEN``, else a new random
        one. On loopback ``token`` (or ``$GAITLAB_TOKEN``) still turns the token on.

        Raises:
            GaitlabError: a malformed origin or token.
        """
        token = token or environ.get(TOKEN_ENV) or None
        if token is None and not is_loopback_host(host):
            token = secrets.token_urlsafe(24)
        if token is not None and not _TOKEN_RE.fullmatch(token):
            raise GaitlabError(
                f"access token (${TOKEN_ENV}): use 16-128 letters, digits, '-' or '_'"
            )
        origins = {normalize_origin(f"http://{name}:{port}") for name in LOOPBACK_NAMES}
        origins |= {normalize_origin(o) for o in allow_origins}
        return cls(port=port, token=token, allowed_origins=frozenset(origins))

    @property
    def cookie_name(self) -> str:
        """The cookie that carries the token (per port: cookies ignore ports)."""
        return f"gaitlab_token_{self.port}"

    def url(self, host: str) -> str:
        """The address to open for ``host`` (with the token, when one is required)."""
        if ":" in host and not host.startswith("["):
            host = f"[{host}]"
        base = f"http://{host}:{self.port}/"
        return f"{base}?{TOKEN_QUERY}={self.token}" if self.token else base

    def _token_ok(self, presented: str | None) -> bool:
        return (
            self.token is not None
            and presented is not None
            and hmac.compare_digest(presented.encode(), self.token.encode())
        )


@dataclass(frozen=True)
class AccessDecision:
    """The answer to one request."""

    allowed: bool
    reason: str = ""
    """Why it was refused (for the log and the 403 page)."""
    set_cookie: str | None = None
    """A ``Set-Cookie`` value to send with the page (the token came in the URL)."""


def _header(headers: Mapping[str, str], name: str) -> str | None:
    value = headers.get(name)
    return None if value is None else str(value)


def _cookie_token(headers: Mapping[str, str], name: str) -> str | None:
    raw = _header(headers, "Cookie")
    if not raw:
        return None
    jar = SimpleCookie()
    try:
        jar.load(raw)
    except CookieError:
        return None
    morsel = jar.get(name)
    return morsel.value if morsel is not None else None


def decide(policy: AccessPolicy, path: str, headers: Mapping[str, str]) -> AccessDecision:
    """May this request (HTTP page or websocket handshake) go through?

    Args:
        policy: the server's policy.
        path: the request path with its query string (``/?token=...``).
        headers: the request headers (case-insensitive mapping, like websockets' ``Headers``).
    """
    query = parse_qs(urlsplit(path).query)
    url_token = (query.get(TOKEN_QUERY) or [None])[0]
    cookie_token = _cookie_token(headers, policy.cookie_name)
    token_ok = policy._token_ok(url_token) or policy._token_ok(cookie_token)
    if policy.token is not None and not token_ok:
        return AccessDecision(
            False, "no valid access token: open the URL that `gaitlab serve` printed"
        )
    host = _header(headers, "Host")
    own_origin = _same_origin_of_host(host) if host else None
    trusted = set(policy.allowed_origins)
    if token_ok and own_origin is not None:
        trusted.add(own_origin)
    if policy.token is None and (own_origin is None or own_origin not in trusted):
        return AccessDecision(False, f"Host {host!r} is not this server's address")
    origin = _header(headers, "Origin")
    if origin is not None:
        try:
            normalized = normalize_origin(origin)
        except GaitlabError:
            normalized = None
        if normalized not in trusted:
            return AccessDecision(False, f"Origin {origin!r} is not allowed")
    cookie = None
    if url_token is not None and token_ok and cookie_token != policy.token:
        cookie = f"{policy.cookie_name}={policy.token}; Path=/; HttpOnly; SameSite=Strict"
    return AccessDecision(True, set_cookie=cookie)
