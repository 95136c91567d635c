"""Request-scoped dependencies: a database session (read-only for GETs), the settings, the queue, the policy cache,
and the API-key guard on mutating endpoints and downloads."""

from __future__ import annotations

import hashlib
import hmac
from typing import Annotated, Iterator

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import APIKeyHeader
from rq import Queue
from sqlalchemy.orm import Session

from services.serving.predict import PolicyCache
from services.settings import Settings


def get_session(request: Request) -> Iterator[Session]:
    with request.app.state.sessions() as session:
        yield session


def get_read_session(request: Request) -> Iterator[Session]:
    with request.app.state.read_sessions() as session:
        yield session


def app_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_queue(request: Request) -> Queue:
    return request.app.state.queue


def get_cache(request: Request) -> PolicyCache:
    return request.app.state.policies


SessionDep = Annotated[Session, Depends(get_session)]
ReadSessionDep = Annotated[Session, Depends(get_read_session)]
SettingsDep = Annotated[Settings, Depends(app_settings)]
QueueDep = Annotated[Queue, Depends(get_queue)]
CacheDep = Annotated[PolicyCache, Depends(get_cache)]


# auto_error=False: a missing key is answered below, with the service's own 401 message.
_api_key_header = APIKeyHeader(
    name="X-API-Key", auto_error=False, description="the service's key (HANDEYE_API_KEY)"
)


def _digest(key: str) -> bytes:
    return hashlib.sha256(key.encode()).digest()


def require_api_key(
    settings: SettingsDep, x_api_key: Annotated[str | None, Depends(_api_key_header)] = None
) -> None:
    if settings.api_key is None:
        return
    if not x_api_key:
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "this endpoint needs the service's API key in the X-API-Key header",
        )
    # compare_digest on fixed-length digests: the time taken reveals neither how much of a guessed
    # key was right nor how long the real key is.
    if not hmac.compare_digest(_digest(x_api_key), _digest(settings.api_key)):
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED, "the X-API-Key header does not match the service's API key"
        )


ApiKeyDep = Depends(require_api_key)
