"""Service settings: flags override ``FMGUARD_*`` environment variables, which override defaults.

A service with no token refuses to bind anything but loopback (:class:`UnsafeBindError`), so
the mutating endpoints are never open on a network.
"""

from __future__ import annotations

import ipaddress
from typing import Literal

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


class UnsafeBindError(ValueError):
    """A non-loopback HTTP bind was requested without a token."""


def is_loopback(host: str) -> bool:
    if host in ("localhost", "localhost.localdomain"):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name other than localhost: treat as public
        return False


class Settings(BaseSettings):
    """One service's settings (``FMGUARD_HTTP_HOST``, ``FMGUARD_TOKEN``, ``FMGUARD_DB`` ...)."""

    model_config = SettingsConfigDict(env_prefix="FMGUARD_", extra="ignore")

    http_host: str = "127.0.0.1"
    http_port: int = Field(default=8000, ge=0, le=65535)
    http: bool = True
    token: str | None = Field(default=None, description="bearer token for mutating endpoints")
    db: str = "fmguard.db"
    prefix: str = "fmguard"
    keys: str | None = None
    forecaster: str = "ar"
    queue_size: int = Field(default=1024, ge=1)
    snapshot_interval: float = Field(default=5.0, gt=0)
    estimates_block: bool = True
    batch_wait_ms: float = Field(default=0.0, ge=0.0, le=10_000.0)
    estimates_encoding: Literal["json", "binary"] = "json"

    @model_validator(mode="after")
    def _refuse_open_bind(self) -> Settings:
        if self.token == "":
            self.token = None
        if self.http and self.token is None and not is_loopback(self.http_host):
            raise UnsafeBindError(
                f"refusing to bind {self.http_host}: without a token (--token or FMGUARD_TOKEN) "
                "the API only listens on loopback"
            )
        return self
