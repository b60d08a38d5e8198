"""uvicorn with the service's connection limits (:func:`uvicorn_config`).

uvicorn's own: ``limit_concurrency`` (connections or requests at once, 503 beyond),
``timeout_keep_alive`` (an idle connection between requests), ``h11_max_incomplete_event_size``
(request line and headers, 400 beyond). uvicorn has no timeout for a request's headers: a
connection that sends nothing, or a header a byte at a time, stays open (50 such connections
stayed open 82 s). :func:`header_timeout_protocol` adds one: each request's line and headers
must arrive within ``--header-timeout`` seconds of the connection opening or of the previous
response, else the connection is closed. The body then has ``--body-timeout``
(:mod:`fmguard.api.guard`).
"""

from __future__ import annotations

import asyncio
from typing import Any

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

from .config import Settings


def header_timeout_protocol(seconds: float) -> type[H11Protocol]:
    """uvicorn's h11 protocol, closing a connection whose request headers are not complete
    ``seconds`` after it opened or after its previous response."""

    class HeaderTimeoutProtocol(H11Protocol):
        header_timeout = seconds
        _header_timer: asyncio.TimerHandle | None = None

        def _arm(self) -> None:
            self._disarm()
            self._header_timer = self.loop.call_later(self.header_timeout, self._expired)

        def _disarm(self) -> None:
            if self._header_timer is not None:
                self._header_timer.cancel()
                self._header_timer = None

        def _expired(self) -> None:
            self._header_timer = None
            if self.conn.their_state is h11.IDLE and not self.transport.is_closing():
                self.transport.close()  # no request in progress: nothing to answer

        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            self._arm()

        def data_received(self, data: bytes) -> None:
            super().data_received(data)
            if self.conn.their_state is not h11.IDLE:  # a request's headers are complete
                self._disarm()

        def on_response_complete(self) -> None:
            super().on_response_complete()
            if not self.transport.is_closing() and self.conn.their_state is h11.IDLE:
                self._arm()  # waiting for the next request on this connection

        def connection_lost(self, exc: Exception | None) -> None:
            self._disarm()
            super().connection_lost(exc)

    return HeaderTimeoutProtocol


def uvicorn_config(settings: Settings) -> dict[str, Any]:
    """The keyword arguments of ``uvicorn.Config`` that set the connection limits."""
    return {
        "http": header_timeout_protocol(settings.header_timeout),
        "limit_concurrency": settings.limit_concurrency,
        "timeout_keep_alive": settings.timeout_keep_alive,
        "h11_max_incomplete_event_size": settings.max_header_bytes,
    }
