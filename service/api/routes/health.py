"""``GET /healthz``."""

from __future__ import annotations

import time

from fastapi import APIRouter

from ..deps import RuntimeDep
from ..schemas import Health

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health)
def healthz(runtime: RuntimeDep) -> Health:
    return Health(
        status="ok",
        streams=len(runtime.streams),
        rounds=runtime.rounds,
        uptime_s=time.time() - runtime.started_at,
        pending=runtime.pending(),
        calibrations_waiting=runtime.calibrations_waiting,
    )
