"""A route's computation under a time limit, stopped as soon as its client goes away.

The calibration routes' maths runs in a worker thread (:func:`bounded`), under a
:class:`services.work_limit.WorkLimit` of ``HANDEYE_REQUEST_WORK_S``; meanwhile the event loop
asks the connection every ``POLL_S`` whether the client has gone, and abandons the work if so. A
request past its limit is a 503 that names the setting (the service refuses to spend more on one
request, not the request's fields), with Retry-After like the service's other 503s.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable
from typing import ParamSpec, TypeVar

import anyio
from fastapi import HTTPException, Request, status

from services.settings import Settings
from services.work_limit import WorkLimit, WorkStopped, limited

log = logging.getLogger("handeye.api")

POLL_S = 0.1  # how often a running request looks for its client's disconnect
SETTING = "HANDEYE_REQUEST_WORK_S"

P = ParamSpec("P")
R = TypeVar("R")


async def bounded(
    request: Request, settings: Settings, work: Callable[P, R], *args: P.args, **kwargs: P.kwargs
) -> R:
    """``work(*args, **kwargs)`` in a worker thread, stopped past ``settings.request_work_s`` or
    when the client disconnects."""
    limit = WorkLimit(settings.request_work_s)

    def run() -> R:
        with limited(limit):
            return work(*args, **kwargs)

    async def watch() -> None:
        while not await request.is_disconnected():
            await anyio.sleep(POLL_S)
        limit.abandon()

    watcher = asyncio.ensure_future(watch())
    try:
        return await anyio.to_thread.run_sync(run)
    except WorkStopped as exc:
        if exc.abandoned:
            log.info("a request's client went away; its work was stopped", extra={"path": request.url.path})
        else:
            log.warning(
                "a request ran past %s (%g s); its work was stopped",
                SETTING,
                exc.limit_s,
                extra={"path": request.url.path},
            )
        raise HTTPException(
            status.HTTP_503_SERVICE_UNAVAILABLE,
            f"this request's computation ran past {exc.limit_s:g} s ({SETTING}) and was stopped; "
            "send fewer samples, or ask the operator to raise the limit",
            headers={"Retry-After": str(settings.retry_after_s)},
        ) from exc
    finally:
        watcher.cancel()
