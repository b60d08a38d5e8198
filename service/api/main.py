"""The app factory: builds the FastAPI app and mounts the routers listed in one place."""

from __future__ import annotations

from collections.abc import Sequence

from fastapi import APIRouter, FastAPI

from ..runtime import Runtime
from .config import Settings
from .routes import dashboard, health, metrics, streams

#: routers every app mounts
ROUTERS: list[APIRouter] = [health.router, streams.router, metrics.router, dashboard.router]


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
    for router in [*ROUTERS, *extra_routers]:
        app.include_router(router)
    return app
