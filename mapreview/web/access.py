"""Who may reach the review server: Host, Origin and token checks at the HTTP/WebSocket handshake.

viser serves its page and its WebSocket from one ``websockets`` server and offers no hook to
refuse a connection. :func:`start_guarded` is the seam: it builds the ``ViserServer`` while
``websockets.asyncio.server.serve`` is replaced by a subclass that puts
:meth:`AccessPolicy.process_request` in front of viser's own request handler, then restores it.
The server is started inside viser's constructor, so the guard covers every request from the
first one; if a viser release stops starting its server that way, :func:`start_guarded` stops
the server and refuses to run unguarded.

The checks (:meth:`AccessPolicy.refusal`), for every request:

- **Host**: on a loopback bind the ``Host`` header must name the loopback (``localhost``,
  ``127.0.0.1``, ``[::1]``) or an allowed origin's host — a page of another site whose name was
  made to resolve to 127.0.0.1 (DNS rebinding) is refused.
- **Token**: when a token is set (always off loopback), a request must carry it: ``?token=`` in
  the URL (the page then gets it as a cookie, as Jupyter does, because viser's client opens its
  WebSocket without the page's query), the cookie ``mapreview-token-<port>``, or the header
  ``Authorization: Bearer <token>``.
- **Origin** (WebSocket upgrades and any request that carries one): a browser's ``Origin`` must be the page's own origin (its host
  and port equal the ``Host`` header) or one of ``allowed_origins`` (``*`` allows any). Clients
  that send no Origin (scripts, not browsers) pass this check; the token still applies to them.

A refused request gets a plain 401/403 page that names what is missing and nothing else.
"""

from __future__ import annotations

import hmac
import http
import inspect
import ipaddress
import logging
import secrets
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from http.cookies import SimpleCookie
from typing import Any, TypeVar
from urllib.parse import parse_qs, urlsplit

from mapreview.errors import ServerError

log = logging.getLogger(__name__)

T = TypeVar("T")
_PATCH_LOCK = threading.Lock()
LOOPBACK_NAMES = {"localhost", "127.0.0.1", "::1"}


def is_loopback(host: str) -> bool:
    """True when ``host`` (a bind address or a host name) is this machine's loopback only."""
    h = host.strip().strip("[]").lower()
    if h in LOOPBACK_NAMES or h.endswith(".localhost"):
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        return False


def new_token() -> str:
    """A fresh random access token (URL-safe, 192 bits)."""
    return secrets.token_urlsafe(24)


def normalize_origin(origin: str) -> str:
    """``scheme://host[:port]`` in lower case without a trailing slash (``*`` stays ``*``)."""
    origin = origin.strip().rstrip("/").lower()
    if origin == "*":
        return origin
    parts = urlsplit(origin)
    if not parts.scheme or not parts.netloc:
        return origin
    default = {"http": 80, "https": 443}.get(parts.scheme)
    netloc = parts.hostname or ""
    if ":" in netloc:
        netloc = f"[{netloc}]"
    if parts.port is not None and parts.port != default:
        netloc += f":{parts.port}"
    return f"{parts.scheme}://{netloc}"


def _host_of(netloc: str) -> str:
    """The host name of a ``Host`` header value (``[::1]:8080`` → ``::1``)."""
    return (urlsplit(f"//{netloc}").hostname or "").lower()


@dataclass
class AccessPolicy:
    """The access rules of one review server bound to ``host``:``port``.

    ``token``: required from every request when set (``None`` = no token; only allowed on a
    loopback bind). ``allowed_origins``: origins besides the page's own that may open the
    WebSocket, e.g. ``https://review.example.org`` for the app behind a reverse proxy.
    """

    host: str
    port: int
    token: str | None = None
    allowed_origins: Sequence[str] = field(default_factory=tuple)
    refused: int = 0  # requests refused so far (for the log and tests)

    def __post_init__(self) -> None:
        origins = self.allowed_origins
        if isinstance(origins, str):  # one origin, or several separated by commas or spaces
            origins = origins.replace(",", " ").split()
        self.allowed_origins = tuple(normalize_origin(str(o)) for o in origins if str(o).strip())
        if self.token is None and not is_loopback(self.host):
            raise ServerError(f"{self.host}:{self.port} is not a loopback address: the review server needs an access token there — give --token TOKEN or let `mapreview serve` make one")

    @property
    def cookie_name(self) -> str:
        # Cookies are shared by all ports of a host: the port keeps two servers apart.
        return f"mapreview-token-{self.port}"

    # ------------------------------------------------------------------------------ checks
    def _token_of(self, request: Any) -> tuple[str | None, bool]:
        """The token a request carries and whether it came in the URL's query."""
        query = parse_qs(urlsplit(request.path).query)
        if query.get("token"):
            return query["token"][0], True
        auth = request.headers.get("Authorization", "")
        if auth.lower().startswith("bearer "):
            return auth[7:].strip(), False
        cookies = SimpleCookie()
        for header in request.headers.get_all("Cookie"):
            try:
                cookies.load(header)
            except Exception:  # a malformed cookie header carries no token
                continue
        morsel = cookies.get(self.cookie_name)
        return (morsel.value if morsel is not None else None), False

    def _host_allowed(self, host_header: str) -> bool:
        if not is_loopback(self.host):
            return True  # reachable by any name: the token protects it
        name = _host_of(host_header)
        if is_loopback(name):
            return True
        return "*" in self.allowed_origins or any(_host_of(urlsplit(o).netloc) == name for o in self.allowed_origins)

    def _origin_allowed(self, origin: str | None, host_header: str) -> bool:
        if origin is None:
            return True  # not a browser (browsers always send Origin on a WebSocket)
        o = normalize_origin(origin)
        if "*" in self.allowed_origins or o in self.allowed_origins:
            return True
        parts = urlsplit(o)
        if not parts.netloc:
            return False  # "null" (sandboxed frames, file:// pages) and other opaque origins
        own = normalize_origin(f"{parts.scheme}://{host_header}")
        return o == own

    def refusal(self, request: Any) -> tuple[int, str] | None:
        """``(status, reason)`` when the request must be refused, ``None`` when it may pass."""
        headers = request.headers
        for name in ("Host", "Origin", "Upgrade", "Authorization"):
            if len(headers.get_all(name)) > 1:
                return 400, f"the request has several {name} headers"
        host_header = headers.get("Host", "")
        if not self._host_allowed(host_header):
            return 403, f"host name {host_header!r} is not allowed for this server (use http://127.0.0.1:{self.port}/, or add the origin with --allow-origin)"
        if self.token:
            given, _ = self._token_of(request)
            if given is None or not hmac.compare_digest(given.encode(), self.token.encode()):
                return 401, "this review server needs its access token: open the address that `mapreview serve` printed (it ends in ?token=…)"
        # Every request that names an origin (a browser's WebSocket always does), whatever its
        # Upgrade header says: a foreign page gets nothing from this server.
        if not self._origin_allowed(headers.get("Origin"), host_header):
            return 403, f"origin {headers.get('Origin')!r} may not connect to this review server (allow it with --allow-origin)"
        return None

    # ------------------------------------------------------------------------------ websockets glue
    def wrap(self, inner: Callable[..., Any] | None, page: Any = None) -> Callable[..., Any]:
        """A ``process_request`` for ``websockets`` that applies :meth:`refusal` before ``inner``
        (viser's page server) and hands the token to the page as a cookie. ``page``
        (:class:`mapreview.web.page.PageAdditions`) answers its alive and plot-click requests and adds its
        script to the page, behind the same checks."""
        from websockets.datastructures import Headers
        from websockets.http11 import Response

        async def process_request(connection: Any, request: Any) -> Any:
            refused = self.refusal(request)
            if refused is not None:
                status, reason = refused
                self.refused += 1
                log.warning("refused %s %s from %s: %s", "WebSocket" if request.headers.get("Upgrade") else "HTTP", urlsplit(request.path).path, getattr(connection, "remote_address", "?"), reason)
                body = f"{status} {http.HTTPStatus(status).phrase}: {reason}\n".encode()
                return Response(status, http.HTTPStatus(status).phrase, Headers({"Content-Type": "text/plain; charset=utf-8", "Content-Length": str(len(body))}), body)
            if page is not None and page.answers(request):
                return page.respond(request)
            response = inner(connection, request) if inner is not None else None
            if inspect.isawaitable(response):
                response = await response
            if page is not None:
                response = page.rewrite(request, response)
            if response is not None and self.token and self._token_of(request)[1]:
                response.headers["Set-Cookie"] = f"{self.cookie_name}={self.token}; Path=/; HttpOnly; SameSite=Strict"
            return response

        return process_request


def start_guarded(make_server: Callable[[], T], policy: AccessPolicy, stop: Callable[[T], None], page: Any = None) -> T:
    """Call ``make_server()`` (which builds and starts a ``viser.ViserServer``) with ``policy``
    in front of every request of the server it starts (and ``page``'s additions, see
    :meth:`AccessPolicy.wrap`); see the module's docstring."""
    import websockets.asyncio.server as ws_server

    original = ws_server.serve
    installed: list[bool] = []

    class GuardedServe(original):  # type: ignore[misc, valid-type]
        def __init__(self, handler: Any, *args: Any, process_request: Callable[..., Any] | None = None, **kwargs: Any) -> None:
            installed.append(True)
            super().__init__(handler, *args, process_request=policy.wrap(process_request, page), **kwargs)

    with _PATCH_LOCK:
        ws_server.serve = GuardedServe  # type: ignore[misc]  # the patch this function exists for
        try:
            server = make_server()
        finally:
            ws_server.serve = original  # type: ignore[misc]
    if not installed:
        stop(server)
        raise ServerError("this viser version does not start its server through websockets.asyncio.server.serve, so mapreview cannot check Origin and token — install the viser version pinned in pyproject.toml")
    return server
