"""HTTP clients of the fmguard service (httpx, sync and async), typed with its pydantic models.

    from fmguard.clients.client import Client
    with Client("http://127.0.0.1:8000", token=None) as c:
        c.configure("grid", channels=34, L=100, T_w=110, T_c=200, theta=1, alpha_s=0.001)
        print(c.status("grid").phase, c.streams().count)
        for a in c.alarms("grid", since=500).data: ...

Every call returns the service's response model (:mod:`fmguard.api.schemas`): ``streams`` ->
:class:`StreamsPublic`, ``status``/``configure``/``recalibrate`` -> :class:`StreamStatus`,
``alarms`` -> :class:`AlarmsPublic`. An error answer raises :class:`ServiceError` carrying the
HTTP status and the service's ``detail`` (404 unknown stream, 401/403 token, 422 bad config);
a configuration is validated locally first (:class:`StreamConfig`), so a bad value raises
pydantic's ``ValidationError`` before any request.
"""

from __future__ import annotations

from typing import Any

import httpx
from fmguard.api.schemas import AlarmsPublic, Health, StreamConfig, StreamsPublic, StreamStatus

DEFAULT_URL = "http://127.0.0.1:8000"


class ServiceError(RuntimeError):
    """The service answered with an error status."""

    def __init__(self, status_code: int, detail: Any, method: str, url: str) -> None:
        super().__init__(f"{method} {url}: {status_code} {detail}")
        self.status_code = status_code
        self.detail = detail


def _headers(token: str | None) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"} if token else {}


def _check(r: httpx.Response) -> httpx.Response:
    if r.is_error:
        try:
            detail = r.json().get("detail", r.text)
        except ValueError:
            detail = r.text
        raise ServiceError(r.status_code, detail, r.request.method, str(r.request.url))
    return r


def _config(channels: int | None, config: StreamConfig | dict | None, **params: Any) -> dict:
    if isinstance(config, StreamConfig):
        body = config.model_dump(exclude_none=True)
    else:
        body = dict(config or {})
    if channels is not None:
        body["channels"] = channels
    body.update({k: v for k, v in params.items() if v is not None})
    # validate locally (same model as the service): a bad value fails before the request
    return StreamConfig.model_validate(body).model_dump(exclude_none=True)


def _alarm_params(since: int | None, limit: int | None) -> dict[str, int]:
    p: dict[str, int] = {}
    if since is not None:
        p["since"] = since
    if limit is not None:
        p["limit"] = limit
    return p


class Client:
    """Synchronous client (a context manager; or call :meth:`close`)."""

    def __init__(self, url: str = DEFAULT_URL, *, token: str | None = None, timeout: float = 10.0):
        self.http = httpx.Client(base_url=url, headers=_headers(token), timeout=timeout)

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self.http.close()

    def health(self) -> Health:
        return Health.model_validate(_check(self.http.get("/healthz")).json())

    def streams(self) -> StreamsPublic:
        return StreamsPublic.model_validate(_check(self.http.get("/streams")).json())

    def status(self, stream: str) -> StreamStatus:
        r = _check(self.http.get(f"/streams/{stream}/status"))
        return StreamStatus.model_validate(r.json())

    def configure(
        self, stream: str, channels: int | None = None, config: StreamConfig | dict | None = None,
        **params: Any,
    ) -> StreamStatus:  # fmt: skip
        """``PUT /streams/{id}``: create or reconfigure (a changed config restarts warmup)."""
        body = _config(channels, config, **params)
        r = _check(self.http.put(f"/streams/{stream}", json=body))
        return StreamStatus.model_validate(r.json())

    def recalibrate(self, stream: str) -> StreamStatus:
        r = _check(self.http.post(f"/streams/{stream}/recalibrate"))
        return StreamStatus.model_validate(r.json())

    def delete(self, stream: str) -> None:
        _check(self.http.delete(f"/streams/{stream}"))

    def alarms(
        self, stream: str, since: int | None = None, limit: int | None = None
    ) -> AlarmsPublic:
        r = _check(self.http.get(f"/streams/{stream}/alarms", params=_alarm_params(since, limit)))
        return AlarmsPublic.model_validate(r.json())


class AsyncClient:
    """The same calls on ``httpx.AsyncClient`` (``async with AsyncClient(url) as c``)."""

    def __init__(self, url: str = DEFAULT_URL, *, token: str | None = None, timeout: float = 10.0):
        self.http = httpx.AsyncClient(base_url=url, headers=_headers(token), timeout=timeout)

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self.http.aclose()

    async def health(self) -> Health:
        return Health.model_validate(_check(await self.http.get("/healthz")).json())

    async def streams(self) -> StreamsPublic:
        return StreamsPublic.model_validate(_check(await self.http.get("/streams")).json())

    async def status(self, stream: str) -> StreamStatus:
        r = _check(await self.http.get(f"/streams/{stream}/status"))
        return StreamStatus.model_validate(r.json())

    async def configure(
        self, stream: str, channels: int | None = None, config: StreamConfig | dict | None = None,
        **params: Any,
    ) -> StreamStatus:  # fmt: skip
        body = _config(channels, config, **params)
        r = _check(await self.http.put(f"/streams/{stream}", json=body))
        return StreamStatus.model_validate(r.json())

    async def recalibrate(self, stream: str) -> StreamStatus:
        r = _check(await self.http.post(f"/streams/{stream}/recalibrate"))
        return StreamStatus.model_validate(r.json())

    async def delete(self, stream: str) -> None:
        _check(await self.http.delete(f"/streams/{stream}"))

    async def alarms(
        self, stream: str, since: int | None = None, limit: int | None = None
    ) -> AlarmsPublic:
        params = _alarm_params(since, limit)
        r = _check(await self.http.get(f"/streams/{stream}/alarms", params=params))
        return AlarmsPublic.model_validate(r.json())
