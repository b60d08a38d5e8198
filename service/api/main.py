"""The app factory: builds the FastAPI app and mounts the routers listed in one place.

Adding a router (for example the dashboard): create ``service/api/routes/<name>.py`` exposing
``router`` and list its module in :data:`OPTIONAL_ROUTERS` (already listed modules that do not
exist yet are skipped), or pass it to :func:`create_app` in ``extra_routers``. A live view can
subscribe to per-step estimates through ``app.state.fanout`` (:class:`fmguard.runtime.Fanout`,
asyncio-safe, for Server-Sent Events).
"""

from __future__ import annotations

from collections.abc import Sequence

from fastapi import APIRouter, FastAPI

from ..optional import import_optional
from ..runtime import Fanout, Runtime
from .config import Settings
from .routes import health, metrics, streams

#: routers every app mounts
ROUTERS: list[APIRouter] = [health.router, streams.router, metrics.router]
#: modules with a ``router`` attribute, mounted when they exist
OPTIONAL_ROUTERS: tuple[str, ...] = ("fmguard.api.routes.dashboard",)


def _optional_routers() -> list[APIRouter]:
    modules = (import_optional(name) for name in OPTIONAL_ROUTERS)
    return [module.router for module in modules if module is not None]


def create_app(
    runtime: Runtime,
    settings: Settings | None = None,
    *,
    extra_routers: Sequence[APIRouter] = (),
) -> FastAPI:
    """The API of one service around ``runtime`` (which the caller starts and stops)."""
    settings = settings or Settings()
    app = FastAPI(
        title="fmguard",
        summary="Streaming attack detection with a time-series foundation model (Algorithm 1)",
        version="0.1.0",
    )
    app.state.runtime = runtime
    app.state.settings = settings
    app.state.fanout = Fanout()
    runtime.add_listener(app.state.fanout)
    for router in [*ROUTERS, *_optional_routers(), *extra_routers]:
        app.include_router(router)
    return app
