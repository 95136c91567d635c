"""``/healthz``: whether the database and Redis answer, each reported on its own."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response, status
from redis.exceptions import RedisError
from rq import Worker
from sqlalchemy import text
from sqlalchemy.exc import SQLAlchemyError

from api.schemas.health import Check, Health
from services.registry.db import redacted
from services.registry.migrate import current_revision, head_revision

router = APIRouter(tags=["health"])


def _database(request: Request) -> Check:
    engine = request.app.state.engine
    try:
        with engine.connect() as connection:
            connection.execute(text("SELECT 1"))
        revision, head = current_revision(engine), head_revision()
    except SQLAlchemyError as exc:
        return Check(ok=False, detail=f"{redacted(str(engine.url))}: {exc.__class__.__name__}: {exc}")
    if revision != head:
        return Check(
            ok=False, detail=f"schema at revision {revision}, code expects {head}: run handeye db upgrade"
        )
    return Check(ok=True, detail=f"{engine.url.get_backend_name()} at schema revision {revision}")


def _redis(request: Request) -> Check:
    queue = request.app.state.queue
    try:
        queue.connection.ping()
        workers = Worker.count(queue=queue)
        queued = queue.count
    except RedisError as exc:
        return Check(ok=False, detail=f"{redacted(request.app.state.settings.redis_url)}: {exc}")
    return Check(ok=True, detail=f"queue {queue.name}: {queued} waiting, {workers} workers")


@router.get("/healthz", response_model=Health, responses={503: {"model": Health}})
def healthz(request: Request, response: Response) -> Health:
    database, redis = _database(request), _redis(request)
    ok = database.ok and redis.ok
    if not ok:
        response.status_code = status.HTTP_503_SERVICE_UNAVAILABLE
    return Health(status="ok" if ok else "unavailable", database=database, redis=redis)
