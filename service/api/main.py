"""The app factory: builds the FastAPI app, its lifespan and the routers listed in one place.

The lifespan owns what the app adds to the service: on start it creates the dashboard hub
(:class:`fmguard.api.hub.DashboardHub`), registers it with the runtime and subscribes it to the
operator's primary feed when the service has a bus; on stop it undoes both. The runtime and
the bus belong to the caller, who starts and stops them (:class:`fmguard.serve.Service`).

``app.state.stopping`` (a :class:`threading.Event`) tells the open Server-Sent Events feeds to
end: set it before stopping the HTTP server, which waits for open responses before its
lifespan's shutdown runs.
"""

from __future__ import annotations

import threading
from collections.abc import AsyncIterator, Callable, Sequence
from contextlib import asynccontextmanager
from typing import Protocol

from fastapi import APIRouter, FastAPI
from fastapi.staticfiles import StaticFiles

from ..runtime import Runtime
from .config import Settings
from .hub import DashboardHub
from .routes import dashboard, health, metrics, streams

#: routers every app mounts
ROUTERS: list[APIRouter] = [health.router, streams.router, metrics.router, dashboard.router]


class PrimaryFeed(Protocol):
    """What the app needs of the bus: the operator's ``<prefix>/<id>/primary`` messages, as
    ``callback(stream_id, payload)``, until the returned function is called
    (:meth:`fmguard.bus.Bus.subscribe_primary`)."""

    def subscribe_primary(self, callback: Callable[[str, bytes], None]) -> Callable[[], None]: ...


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
    )
    app.state.runtime = runtime
    app.state.settings = settings
    app.state.stopping = threading.Event()
    for router in [*ROUTERS, *extra_routers]:
        app.include_router(router)
    app.mount(
        dashboard.STATIC_PATH, StaticFiles(directory=dashboard.STATIC_DIR), name="dashboard-static"
    )
    return app
