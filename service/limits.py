"""Limits of the service: what a hostile or careless publisher or client may cost it.

Shared by the HTTP API and the bus: both refuse a stream configuration beyond these (the API
with 422, the bus by rejecting the sample), so a stream cannot be given more through one door
than through the other; the service's :class:`fmguard.api.config.Settings` inherits them.

One settings class, :class:`Limits` (``FMGUARD_MAX_STREAMS``, ``FMGUARD_ADMIT`` ...; flags of
``fmguard serve`` override the environment, which overrides these defaults). Every limit is
checked before the service allocates anything for the sample or stream that would exceed it;
what exceeds one is rejected with a reason of :data:`fmguard.payloads.REASONS`, counted, and
costs nothing else (no stream, no queue, no metric child, no publisher).

Admission of streams first seen on the bus (``admit``):

``any``         every id may create a stream (within ``max_streams`` and ``new_streams_per_s``)
``configured``  only streams created through the API (``PUT /streams/{id}``) or restored
``pattern``     ids matching ``admit_pattern`` (a full match of the regular expression)

Default (``admit=None``): ``any`` when the HTTP API listens on loopback only and has no token,
``configured`` as soon as it binds a non-loopback address or a token is set (a deployment that
protects its API must not let any publisher create streams). :func:`admission` states it.

Sequence numbers (:mod:`fmguard.runtime.sequencing`): ``k`` is within ``[0, 2**63 - 1]``
(SQLite INTEGER); a forward jump of more than ``max_jump`` samples is ``suspected_forgery``
until ``forgery_resync`` consecutive samples (each exactly one ahead of the previous) confirm
it; ``k = 0`` restarts a sequence only with ``allow_restart``.
"""

from __future__ import annotations

import re
from typing import Any, Literal

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

#: the bounds of SQLite's INTEGER (sequence numbers, ``since``)
INT64_MIN = -(2**63)
INT64_MAX = 2**63 - 1
#: largest sequence number
MAX_SEQ = INT64_MAX


class LimitError(ValueError):
    """A stream configuration beyond a limit (``max_channels``, ``max_L`` ...)."""


class Limits(BaseSettings):
    """The bus and runtime limits of one service (defaults are the safe ones)."""

    model_config = SettingsConfigDict(env_prefix="FMGUARD_", extra="ignore")

    max_streams: int = Field(default=256, ge=1, description="streams, configured and auto-created")
    max_channels: int = Field(default=256, ge=1, le=4096, description="m per stream")
    max_L: int = Field(default=512, ge=2, description="context length L per stream")
    max_T_w: int = Field(default=10_000, ge=1, description="warmup length T_w per stream")
    max_T_c: int = Field(default=20_000, ge=1, description="calibration length T_c per stream")
    max_parity_learn: int = Field(
        default=100_000, ge=100, description="parity learning length per stream"
    )
    max_payload_bytes: int = Field(default=256 * 1024, ge=16, description="bytes per sample")
    admit: Literal["any", "configured", "pattern"] | None = None
    admit_pattern: str | None = None
    new_streams_per_s: float = Field(default=10.0, gt=0, description="stream creations/s")
    new_streams_burst: int = Field(default=20, ge=1, description="creations at once")
    idle_timeout: float = Field(default=3600.0, ge=0, description="s; 0 = never (auto only)")
    max_jump: int = Field(default=1000, ge=1, description="largest forward jump of k")
    forgery_resync: int = Field(default=20, ge=1, description="consistent samples to resync")
    allow_restart: bool = True
    max_fill_per_round: int = Field(default=32, ge=0, description="gap fills per stream/round")
    shed: Literal["drop-newest", "drop-oldest"] = "drop-newest"
    errors_per_round: int = Field(default=8, ge=1, description="error messages per stream/round")
    estimates_block: bool = False
    publish_block_timeout_s: float = Field(default=1.0, gt=0, description="slow BLOCK put")
    alarm_retention_days: float = Field(default=30.0, ge=0, description="0 = keep forever")
    alarm_retention_rows: int = Field(default=100_000, ge=0, description="0 = no cap")

    @model_validator(mode="after")
    def _check_pattern(self) -> Limits:
        if self.admit == "pattern" and not self.admit_pattern:
            raise ValueError("admit=pattern needs admit_pattern (--admit-pattern REGEX)")
        if self.admit_pattern is not None:
            try:
                re.compile(self.admit_pattern)
            except re.error as exc:
                raise ValueError(f"admit_pattern {self.admit_pattern!r}: {exc}") from None
        return self


def admission(limits: Limits, *, http: bool, loopback: bool, token: str | None) -> str:
    """The admission policy in force: ``limits.admit`` if set, else ``any`` for a loopback-only
    API without a token and ``configured`` otherwise (module docstring).

    >>> admission(Limits(), http=True, loopback=True, token=None)
    'any'
    >>> admission(Limits(), http=True, loopback=False, token="t")
    'configured'
    >>> admission(Limits(), http=True, loopback=True, token="t")
    'configured'
    >>> admission(Limits(admit="any"), http=True, loopback=False, token="t")
    'any'
    """
    if limits.admit is not None:
        return limits.admit
    if token or (http and not loopback):
        return "configured"
    return "any"


def window_excess(spec: Any, limits: Limits) -> str | None:
    """Why a stream configuration (defaults resolved: a ``StreamSpec``) exceeds a per-stream
    window limit, naming the flag, or None; ``parity_learn`` counts only where the parity test
    is configured (its memory is only held then). The one check of the HTTP API and the
    runtime."""
    parity = "parity" in (getattr(spec, "tests", None) or ())
    for name, cap in (
        ("L", limits.max_L), ("T_w", limits.max_T_w), ("T_c", limits.max_T_c),
        ("parity_learn", limits.max_parity_learn if parity else None),
    ):  # fmt: skip
        value = getattr(spec, name, None)
        if cap is not None and value is not None and value > cap:
            flag = "--max-" + name.replace("_", "-")
            return f"{name}={value} exceeds this service's limit {cap} ({flag})"
    return None


def memory_bytes(
    m: int,
    L: int,
    T_c: int,
    *,
    history: int = 250,
    queue_size: int = 1024,
    parity_learn: int = 0,
    horizon: int = 0,
) -> int:
    """Estimated bytes one stream may hold: two rings of ``m x 2L`` float64 (the protected
    buffer and the raw one), the calibration residuals and measurements (``2 T_c`` vectors of
    ``m``, ~112 bytes of object each), the online covariances (~6 ``m x m``), the replay
    history (``history x m``), a full queue of JSON samples (~24 bytes a channel) and ~16 kB
    of objects and metric children; with the parity test on (``parity_learn`` > 0) its three
    ``m x m`` learning sums and ``parity_learn / 2`` validation scores; with the horizon test
    (``horizon`` = its ``h`` > 0) its ``h`` waiting forecasts, calibration's ``h``-step
    residuals (``T_c`` vectors of ``m``) and one more ``m x m`` inverse.

    >>> memory_bytes(34, 50, 680) // 1000
    1756
    >>> memory_bytes(34, 50, 680, parity_learn=15000) // 1000
    1844
    >>> memory_bytes(34, 50, 680, horizon=16) // 1000
    2031
    """
    rings = 2 * m * 2 * L * 8
    calibration = 2 * T_c * (8 * m + 112)
    online = 6 * m * m * 8 + history * m * 8
    queue = queue_size * (24 * m + 200)
    parity = 3 * m * m * 8 + (parity_learn // 2) * 8 if parity_learn else 0
    far = horizon * m * 8 + T_c * (8 * m + 112) + m * m * 8 if horizon else 0
    return rings + calibration + online + queue + parity + far + 16_384
