"""Dependencies of the routes: ``RuntimeDep``, ``StoreDep``, ``SettingsDep``, ``TokenDep``.

``TokenDep`` guards every mutating endpoint: no ``Authorization: Bearer`` header is 401, a wrong
token is 403. With no token configured (loopback only, see :mod:`fmguard.api.config`) it lets
every request through. The same check (:func:`token_error`) runs first in the ASGI layer
(:mod:`fmguard.api.guard`), before a body is read; the dependency stays so each route says what
it needs. ``StreamIdDep`` refuses a ``{sid}`` that is not one safe Zenoh key chunk (422,
:func:`fmguard.keys.check_stream_id`).
"""

from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from ..keys import check_stream_id
from ..runtime import Runtime
from ..store import Store
from .config import Settings

_bearer = HTTPBearer(auto_error=False)


def get_runtime(request: Request) -> Runtime:
    return request.app.state.runtime


def get_store(request: Request) -> Store | None:
    return request.app.state.runtime.store


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


RuntimeDep = Annotated[Runtime, Depends(get_runtime)]
StoreDep = Annotated[Store | None, Depends(get_store)]
SettingsDep = Annotated[Settings, Depends(get_settings)]


def token_error(expected: str | None, authorization: str | None) -> tuple[int, str] | None:
    """``(status, detail)`` for a request whose ``Authorization`` header does not carry the
    ``expected`` bearer token (401 missing, 403 wrong), None when it does or none is set."""
    if expected is None:
        return None
    scheme, _, credentials = (authorization or "").strip().partition(" ")
    credentials = credentials.strip()
    if scheme.lower() != "bearer" or not credentials:
        return status.HTTP_401_UNAUTHORIZED, "missing bearer token"
    if not hmac.compare_digest(credentials.encode(), expected.encode()):
        return status.HTTP_403_FORBIDDEN, "invalid token"
    return None


def require_token(
    settings: SettingsDep,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> None:
    header = None if credentials is None else f"{credentials.scheme} {credentials.credentials}"
    err = token_error(settings.token, header)
    if err is not None:
        code, detail = err
        headers = {"WWW-Authenticate": "Bearer"} if code == status.HTTP_401_UNAUTHORIZED else None
        raise HTTPException(code, detail=detail, headers=headers)


TokenDep = Depends(require_token)


def valid_stream_id(request: Request) -> str | None:
    """The route's ``{sid}``, checked as one key chunk (422 with the reason)."""
    sid = request.path_params.get("sid")
    if sid is None:
        return None
    try:
        return check_stream_id(sid)
    except ValueError as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, detail=str(exc)) from None


StreamIdDep = Depends(valid_stream_id)
