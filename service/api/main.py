"""The app factory: builds the FastAPI app, its lifespan and the routers listed in one place.

The lifespan owns what the app adds to the service: on start it creates the dashboard hub
(:class:`fmguard.api.hub.DashboardHub`), registers it with the runtime and subscribes it to the
operator's primary feed when the service has a bus; on stop it undoes both. The runtime and
the bus belong to the caller, who starts and stops them (:class:`fmguard.serve.Service`).

Every request passes :class:`fmguard.api.guard.Guard` first (Host, rate, Origin, token and body
size, before a body is read); with ``--cors-origins`` the listed origins also get CORS headers.
``app.state.feed_slots`` caps the open Server-Sent Events feeds (``--max-sse-clients``).

``app.state.stopping`` (a :class:`threading.Event`) tells the open Server-Sent Events feeds to
end: set it before stopping the HTTP server, which waits for open responses before its
lifespan's shutdown runs.
"""

from __future__ import annotations

import math
import threading
from collections.abc import AsyncIterator, Callable, Sequence
from contextlib import asynccontextmanager
from typing import Any, Protocol

from fastapi import APIRouter, FastAPI, Request, status
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles

from ..runtime import Runtime
from .config import Settings
from .guard import Guard
from .hub import DashboardHub
from .routes import dashboard, health, metrics, streams

#: routers every app mounts
ROUTERS: list[APIRouter] = [health.router, streams.router, metrics.router, dashboard.router]


class PrimaryFeed(Protocol):
    """What the app needs of the bus: the operator's ``<prefix>/<id>/primary`` messages, as
    ``callback(stream_id, payload)``, until the returned function is called
    (:meth:`fmguard.bus.Bus.subscribe_primary`)."""

    def subscribe_primary(self, callback: Callable[[str, bytes], None]) -> Callable[[], None]: ...


def _strict_json(x: Any) -> Any:
    """``x`` with NaN and infinities as strings (a 422 echoing ``NaN`` was a 500: the error
    document itself could not be encoded)."""
    if isinstance(x, float) and not math.isfinite(x):
        return str(x)
    if isinstance(x, dict):
        return {k: _strict_json(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_strict_json(v) for v in x]
    return x


async def _validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
    detail = _strict_json(jsonable_encoder(exc.errors()))
    return JSONResponse({"detail": detail}, status_code=status.HTTP_422_UNPROCESSABLE_CONTENT)


def create_app(
    runtime: Runtime,
    settings: Settings | None = None,
    *,
    bus: PrimaryFeed | None = None,
    extra_routers: Sequence[APIRouter] = (),
) -> FastAPI:
    """The API of one service around ``runtime`` (and ``bus``, if any: the primary feed)."""
    settings = settings or Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        hub = DashboardHub(runtime)
        runtime.add_listener(hub)
        unsubscribe = bus.subscribe_primary(hub.on_primary) if bus is not None else None
        app.state.dashboard_hub = hub
        try:
            yield
        finally:
            app.state.stopping.set()
            if unsubscribe is not None:
                unsubscribe()
            runtime.remove_listener(hub)

    app = FastAPI(
        title="fmguard",
        summary="Streaming attack detection with a time-series foundation model (Algorithm 1)",
        version="0.1.0",
        lifespan=lifespan,
        exception_handlers={RequestValidationError: _validation_error},
    )
    app.state.runtime = runtime
    app.state.settings = settings
    app.state.stopping = threading.Event()
    app.state.feed_slots = dashboard.FeedSlots(settings.max_sse_clients)
    for router in [*ROUTERS, *extra_routers]:
        app.include_router(router)
    app.mount(
        dashboard.STATIC_PATH, StaticFiles(directory=dashboard.STATIC_DIR), name="dashboard-static"
    )
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_origins,
            allow_methods=["GET", "PUT", "POST", "DELETE"],
            allow_headers=["Authorization", "Content-Type"],
        )
    app.add_middleware(Guard, settings=settings)  # added last: runs first
    return app
