"""Limits shared by the HTTP API and the bus: one place for their defaults.

Both sides refuse a stream configuration beyond these (the API with 422, the bus by rejecting
the sample), so a stream cannot be given more through one door than through the other. Like
the service's other settings they come from flags (``--max-L``, ``--max-T-w``, ``--max-T-c``)
over ``FMGUARD_*`` environment variables (``FMGUARD_MAX_L`` ...) over these defaults; the
service's :class:`fmguard.api.config.Settings` inherits them.
"""

from __future__ import annotations

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

#: the bounds of SQLite's INTEGER (sequence numbers, ``since``)
INT64_MIN = -(2**63)
INT64_MAX = 2**63 - 1


class Limits(BaseSettings):
    """Largest detector windows a stream may ask for (``L``, ``T_w``, ``T_c``, in samples)."""

    model_config = SettingsConfigDict(env_prefix="FMGUARD_", extra="ignore")

    max_L: int = Field(default=16384, ge=2, le=16384, description="largest context length L")
    max_T_w: int = Field(default=100_000, ge=2, description="largest warmup T_w")
    max_T_c: int = Field(default=100_000, ge=2, description="largest calibration T_c")
