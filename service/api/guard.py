"""The ASGI layer in front of the app: every check that must run before a body is read.

In this order, each answering with ``{"detail": ...}`` and closing the connection when a body
is left unread:

0. The headers total at most ``--max-header-bytes``, or 431 (h11 enforces the same size only
   on headers still incomplete; a request arriving in one read passes it).
1. ``Host`` is one of the accepted names (the bind address, localhost, 127.0.0.1, ``::1`` and
   ``--allowed-hosts``), or 400: a DNS-rebinding page cannot reach the API under its own name.
2. On a mutating method (POST, PUT, PATCH, DELETE), in this order:
   the client's token bucket (``--rate-limit-per-s``, ``--rate-limit-burst``) has a token, or
   429 with ``Retry-After``; an ``Origin`` header, if any, is this service's own origin or
   listed in ``--cors-origins``, or 403 (with or without a token: a browser on another site
   never drives the API); the bearer token (:func:`fmguard.api.deps.token_error`), or 401/403.
3. ``Content-Length`` at most ``--max-body-bytes``, or 413 without reading the body.
4. The body is read here, counting (a chunked body has no ``Content-Length``): 413 as soon as
   it passes the limit, 408 if it takes longer than ``--body-timeout``; the app then gets the
   body from memory, so FastAPI parses at most ``--max-body-bytes``.

FastAPI parses a JSON body before the route's dependencies run (field notes, section 7), so a
token checked only in a dependency comes after the parse: hence this layer.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections import OrderedDict
from urllib.parse import urlsplit

from starlette.datastructures import Headers
from starlette.responses import JSONResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from .config import Settings
from .deps import token_error

MUTATING = frozenset({"POST", "PUT", "PATCH", "DELETE"})
_DEFAULT_PORT = {"http": 80, "https": 443}


class RateLimiter:
    """One token bucket per client: ``burst`` tokens, refilled at ``rate_per_s``.

    At most ``max_clients`` buckets are kept; the least recently seen is forgotten first (a
    forgotten client starts again with a full bucket).
    """

    def __init__(self, rate_per_s: float, burst: int, *, max_clients: int = 10_000) -> None:
        self.rate_per_s = rate_per_s
        self.burst = burst
        self.max_clients = max_clients
        self._buckets: OrderedDict[str, tuple[float, float]] = OrderedDict()

    def wait(self, client: str, now: float | None = None) -> float:
        """Take a token for ``client``: 0.0 if there was one, else the seconds until one."""
        now = time.monotonic() if now is None else now
        tokens, then = self._buckets.pop(client, (float(self.burst), now))
        tokens = min(float(self.burst), tokens + (now - then) * self.rate_per_s)
        wait = 0.0
        if tokens >= 1.0:
            tokens -= 1.0
        else:
            wait = (1.0 - tokens) / self.rate_per_s
        self._buckets[client] = (tokens, now)
        while len(self._buckets) > self.max_clients:
            self._buckets.popitem(last=False)
        return wait


def split_host(value: str) -> tuple[str, int | None] | None:
    """``"[::1]:8000"`` -> ``("::1", 8000)``, ``"Example.org"`` -> ``("example.org", None)``;
    None when it is not a host name with an optional port."""
    value = value.strip().lower()
    if value.startswith("["):
        name, sep, rest = value[1:].partition("]")
        if not sep or (rest and not rest.startswith(":")):
            return None
        port = rest[1:]
    elif value.count(":") > 1:  # a bare IPv6 address
        name, port = value, ""
    else:
        name, _, port = value.partition(":")
    if not name or (port and not port.isdigit()):
        return None
    return name, int(port) if port else None


def host_allowed(name: str, patterns: list[str]) -> bool:
    for p in patterns:
        if p == "*" or name == p or (p.startswith("*.") and name.endswith(p[1:])):
            return True
    return False


def same_origin(origin: str, host: tuple[str, int | None]) -> bool:
    """Whether ``origin`` (``scheme://host[:port]``) names the host and port the request was
    sent to. The scheme is not compared (behind a TLS proxy the page is ``https`` while the
    service sees ``http``); the port is, with the scheme's default when a side omits it."""
    try:
        o = urlsplit(origin)
        o_port = o.port
    except ValueError:
        return False
    if o.scheme not in _DEFAULT_PORT or not o.hostname:
        return False
    default = _DEFAULT_PORT[o.scheme]
    return o.hostname == host[0] and (o_port or default) == (host[1] or default)


class Guard:
    """ASGI middleware applying the checks above with one service's :class:`Settings`."""

    def __init__(self, app: ASGIApp, settings: Settings) -> None:
        self.app = app
        self.settings = settings
        self.hosts = settings.host_names()
        self.cors_origins = set(settings.cors_origins)
        self.limiter = (
            RateLimiter(settings.rate_limit_per_s, settings.rate_limit_burst)
            if settings.rate_limit_per_s > 0
            else None
        )

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = Headers(scope=scope)
        length_header = headers.get("content-length")
        chunked = "transfer-encoding" in headers
        has_body = chunked or (length_header not in (None, "0"))

        async def reject(code: int, detail: str, extra: dict[str, str] | None = None) -> None:
            h = dict(extra or {})
            if has_body:  # the unread body is not drained: the connection ends with the reply
                h["Connection"] = "close"
            await JSONResponse({"detail": detail}, status_code=code, headers=h)(
                scope, receive, send
            )

        header_bytes = sum(len(k) + len(v) for k, v in scope["headers"])
        if header_bytes > self.settings.max_header_bytes:
            await reject(431, f"request headers over {self.settings.max_header_bytes} bytes")
            return
        host = split_host(headers.get("host", ""))
        if host is None or not host_allowed(host[0], self.hosts):
            await reject(400, "invalid Host header")
            return
        if scope["method"] in MUTATING:
            if self.limiter is not None:
                client = scope.get("client")
                wait = self.limiter.wait(client[0] if client else "?")
                if wait > 0:
                    retry = str(max(1, math.ceil(wait)))
                    await reject(429, "too many requests", {"Retry-After": retry})
                    return
            origin = headers.get("origin")
            if origin is not None and not (
                origin.lower() in self.cors_origins or same_origin(origin.lower(), host)
            ):
                await reject(403, f"cross-origin request from {origin!r} refused")
                return
            err = token_error(self.settings.token, headers.get("authorization"))
            if err is not None:
                code, detail = err
                extra = {"WWW-Authenticate": "Bearer"} if code == 401 else None
                await reject(code, detail, extra)
                return
        limit = self.settings.max_body_bytes
        if length_header is not None and length_header.isdigit() and int(length_header) > limit:
            await reject(413, f"request body over {limit} bytes")
            return
        if not has_body:
            await self.app(scope, receive, send)
            return

        # read the body here, counting, within the body timeout
        chunks: list[bytes] = []
        size = 0
        deadline = time.monotonic() + self.settings.body_timeout
        while True:
            try:
                message = await asyncio.wait_for(receive(), deadline - time.monotonic())
            except TimeoutError:
                await reject(
                    408, f"request body not received within {self.settings.body_timeout} s"
                )
                return
            if message["type"] == "http.disconnect":
                return
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > limit:
                await reject(413, f"request body over {limit} bytes")
                return
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        body: Message | None = {
            "type": "http.request",
            "body": b"".join(chunks),
            "more_body": False,
        }

        async def replay() -> Message:
            nonlocal body
            if body is not None:
                message, body = body, None
                return message
            return await receive()

        await self.app(scope, replay, send)
