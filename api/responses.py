"""The error answers each route documents in the OpenAPI, shared so the schema says exactly what
the service sends (every 422 is :class:`ValidationErrorOut`, every other error :class:`ErrorOut`)."""

from __future__ import annotations

from typing import Any

from api.schemas.common import ErrorOut, ValidationErrorOut

Responses = dict[int | str, dict[str, Any]]


def _error(description: str, headers: dict[str, str] | None = None) -> dict[str, Any]:
    doc: dict[str, Any] = {"model": ErrorOut, "description": description}
    if headers:
        doc["headers"] = {
            name: {"description": text, "schema": {"type": "integer"}} for name, text in headers.items()
        }
    return doc


RETRY_AFTER = {"Retry-After": "seconds to wait before trying again"}

INVALID: Responses = {
    422: {"model": ValidationErrorOut, "description": "every bad field: its path, the message and its range"}
}
UNAUTHORIZED: Responses = {401: _error("HANDEYE_API_KEY is set and X-API-Key is missing or wrong")}
TOO_LARGE: Responses = {413: _error("the body is larger than HANDEYE_MAX_BODY_BYTES")}
# Bytes that are not text at all (invalid UTF-8) fail before JSON parsing; bad JSON text is a 422.
UNREADABLE: Responses = {400: _error("the body could not be decoded as text")}
NOT_FOUND: Responses = {404: _error("no such id")}
CORRUPT: Responses = {
    500: _error("the stored weights fail their sha256 check or are not a policy file; they are not served")
}
RATE_LIMITED: Responses = {
    429: _error(
        "this client is over HANDEYE_PREDICT_RATE_PER_S or has HANDEYE_PREDICT_CONCURRENCY "
        "requests in flight",
        RETRY_AFTER,
    )
}
QUEUE_FULL: Responses = {429: _error("HANDEYE_MAX_QUEUED_JOBS jobs are already queued", RETRY_AFTER)}
REDIS_DOWN: Responses = {503: _error("the queue (Redis) is unreachable; nothing was created", RETRY_AFTER)}


def conflict(description: str) -> Responses:
    return {409: _error(description)}
