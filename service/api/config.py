"""Service settings: flags override ``FMGUARD_*`` environment variables, which override defaults.

A service with no token refuses to bind anything but loopback (:class:`UnsafeBindError`), so
the mutating endpoints are never open on a network; a token shorter than
:data:`MIN_TOKEN_LENGTH` characters is refused. The HTTP limits (body size, timeouts,
connections, live feeds, request rate, hosts and origins) are listed in the README, "Limits and
hardening"; the detector's window limits come from :class:`fmguard.limits.Limits`, shared with
the bus.
"""

from __future__ import annotations

import ipaddress
from typing import Annotated, Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import NoDecode, SettingsConfigDict

from ..limits import Limits

#: the shortest bearer token accepted (characters)
MIN_TOKEN_LENGTH = 16


class UnsafeBindError(ValueError):
    """A non-loopback HTTP bind was requested without a token."""


def is_loopback(host: str) -> bool:
    if host in ("localhost", "localhost.localdomain"):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name other than localhost: treat as public
        return False


class Settings(Limits):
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
    batch_wait_ms: float = Field(default=0.0, ge=0.0, le=10_000.0)
    prefetch: bool = True
    calibration_budget_ms: float = Field(
        default=5.0, ge=0.0, le=10_000.0,
        description="worker time per round for calibration fits (0: each in its step)",
    )  # fmt: skip
    estimates_encoding: Literal["json", "binary"] = "json"
    estimates_burst_kb: int = Field(
        default=256, ge=0,
        description="pause 0.5 ms after every this many KiB of a round's estimates (0: never)",
    )  # fmt: skip

    # HTTP limits (README, "Limits and hardening")
    max_body_bytes: int = Field(default=65_536, ge=1, description="request body limit (413)")
    header_timeout: float = Field(
        default=10.0, gt=0, description="seconds for a request line and headers to arrive"
    )
    body_timeout: float = Field(default=10.0, gt=0, description="seconds for a body (408)")
    timeout_keep_alive: int = Field(default=5, ge=1, description="idle keep-alive seconds")
    max_header_bytes: int = Field(
        default=16_384, ge=1024, description="request line and headers (431 beyond)"
    )
    limit_concurrency: int = Field(
        default=128, ge=1, description="connections or requests at once (uvicorn; 503 beyond)"
    )
    max_sse_clients: int = Field(default=32, ge=0, description="open live feeds (503 beyond)")
    rate_limit_per_s: float = Field(
        default=20.0, ge=0, description="mutating requests per second per client IP (0: off)"
    )
    rate_limit_burst: int = Field(default=40, ge=1, description="token bucket size")
    allowed_hosts: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="Host header values accepted besides the bind address and localhost",
    )
    cors_origins: Annotated[list[str], NoDecode] = Field(
        default_factory=list, description="foreign origins allowed to call mutating endpoints"
    )

    @field_validator("allowed_hosts", "cors_origins", mode="before")
    @classmethod
    def _comma_list(cls, v: object) -> object:
        if isinstance(v, str):
            return [s.strip() for s in v.split(",") if s.strip()]
        return v

    @field_validator("cors_origins")
    @classmethod
    def _plain_origins(cls, v: list[str]) -> list[str]:
        out = []
        for o in v:
            o = o.rstrip("/").lower()
            if o == "*" or "://" not in o:
                raise ValueError(f"cors origin {o!r}: give scheme://host[:port], not a wildcard")
            out.append(o)
        return out

    @field_validator("token")
    @classmethod
    def _long_token(cls, v: str | None) -> str | None:
        if v is not None and v != "" and len(v) < MIN_TOKEN_LENGTH:
            raise ValueError(
                f"token too short ({len(v)} characters; at least {MIN_TOKEN_LENGTH}, e.g. "
                "python -c 'import secrets; print(secrets.token_urlsafe(32))')"
            )
        return v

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

    def host_names(self) -> list[str]:
        """Host header names accepted (without port): the bind address, localhost,
        127.0.0.1, ::1, then ``allowed_hosts`` (``*`` any, ``*.example.org`` a domain)."""
        names = [self.http_host, "localhost", "127.0.0.1", "::1", *self.allowed_hosts]
        return list(dict.fromkeys(n.lower().strip("[]") for n in names))


def one_line(exc: Exception) -> str:
    """A settings error as one line: ``token: token too short (...)``."""
    errors = getattr(exc, "errors", None)
    if errors is None:
        return str(exc)
    parts = []
    for e in errors(include_url=False):
        msg = str(e["msg"]).removeprefix("Value error, ")
        loc = ".".join(str(x) for x in e["loc"])
        parts.append(f"{loc}: {msg}" if loc else msg)
    return "; ".join(parts)
