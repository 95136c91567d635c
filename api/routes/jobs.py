"""``/jobs``: submit, list, inspect and cancel training jobs; download a job's recording."""

from __future__ import annotations

import logging
from typing import Annotated

from fastapi import APIRouter, Header, HTTPException, Query, Response, status
from fastapi.exceptions import RequestValidationError
from pydantic import ValidationError
from redis.exceptions import RedisError
from rq import Queue
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from api.deps import ApiKeyDep, QueueDep, ReadSessionDep, SessionDep, SettingsDep
from api.responses import (
    INVALID,
    NOT_FOUND,
    QUEUE_FULL,
    REDIS_DOWN,
    TOO_LARGE,
    UNAUTHORIZED,
    UNREADABLE,
    conflict,
)
from api.schemas import MAX_OFFSET, JobCreated, JobList, JobOut
from services.registry import jobs
from services.registry.trained_models import get_artifact, get_model
from services.registry.tables import Job, JobStatus, Model
from services.settings import Settings
from services.spec import JobSpec
from services.learning.training import warm_start_problem
from worker.queue import enqueue

router = APIRouter(prefix="/jobs", tags=["jobs"], responses=INVALID)
log = logging.getLogger("handeye.api")


def _check_limits(spec: JobSpec, settings: Settings) -> None:
    """The service's own ceilings on a spec, reported like the spec's own validation errors."""
    limits = (
        ("budget", "max_episodes", spec.budget.max_episodes, settings.max_episodes, "HANDEYE_MAX_EPISODES"),
        ("budget", "max_seconds", spec.budget.max_seconds, settings.max_seconds, "HANDEYE_MAX_SECONDS"),
        ("eval_episodes", None, spec.eval_episodes, settings.max_eval_episodes, "HANDEYE_MAX_EVAL_EPISODES"),
    )  # fmt: skip
    errors = []
    for group, name, value, ceiling, env in limits:
        if value > ceiling:
            loc = ("body", group, name) if name else ("body", group)
            errors.append({
                "loc": loc,
                "type": "less_than_equal",
                "msg": f"Input should be less than or equal to {ceiling:g}, this service's limit "
                       f"({env}); got {value:g}",
            })  # fmt: skip
    if errors:
        raise RequestValidationError(errors)


def _check_warm_start(session: Session, spec: JobSpec) -> None:
    """A warm start must name a registered model of ours whose network this job can load."""
    if spec.warm_start is None:
        return
    problem = _warm_start_problem(get_model(session, spec.warm_start.model_id), spec)
    if problem:
        raise RequestValidationError([{
            "loc": ("body", "warm_start", "model_id"), "type": "value_error", "msg": problem,
        }])  # fmt: skip


def _warm_start_problem(model: Model | None, spec: JobSpec) -> str | None:
    model_id = spec.warm_start.model_id
    if model is None:
        return f"no model with id {model_id!r} is registered (GET /models lists them)"
    try:
        source = JobSpec.model_validate(model.spec)
    except ValidationError:
        return f"model {model_id} was trained with a spec this version cannot read; re-train it"
    problem = warm_start_problem(source, spec)
    return f"model {model_id}: {problem}" if problem else None


def _get_job(session, job_id: str) -> Job:
    job = session.get(Job, job_id)
    if job is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no job with id {job_id!r}")
    return job


def _unavailable(settings: Settings, exc: RedisError) -> HTTPException:
    return HTTPException(
        status.HTTP_503_SERVICE_UNAVAILABLE,
        f"the job queue (Redis at {settings.redis_url}) is unreachable ({exc}); no job was "
        f"created, retry in {settings.retry_after_s} s",
        headers={"Retry-After": str(settings.retry_after_s)},
    )


def _create_and_enqueue(
    session: Session, queue: Queue, settings: Settings, spec: JobSpec, spec_json: dict, key: str | None
) -> Job:
    """A new queued job, both in the registry and in Redis, or neither (then 503 or 429)."""
    try:
        queue.connection.ping()  # Redis known down: refuse before anything is written
    except RedisError as exc:
        raise _unavailable(settings, exc) from exc
    queued = jobs.count_queued(session)
    if queued >= settings.max_queued_jobs:
        raise HTTPException(
            status.HTTP_429_TOO_MANY_REQUESTS,
            f"{queued} jobs are queued, this service's limit (HANDEYE_MAX_QUEUED_JOBS="
            f"{settings.max_queued_jobs}); retry once some have started",
            headers={"Retry-After": str(settings.retry_after_s)},
        )
    try:
        job = jobs.create_job(session, spec_json, key, max_attempts=1 + spec.retries)
        session.commit()
    except IntegrityError:  # the same key, submitted concurrently: the other request won
        session.rollback()
        return jobs.job_by_idempotency_key(session, key)
    try:
        enqueue(queue, settings, job)
    except RedisError as exc:
        # Redis went away since the ping: take the row back, so the 503 leaves no job behind (if
        # the RQ job did reach Redis, its worker finds no row and skips it).
        jobs.withdraw(session, job.id)
        session.commit()
        raise _unavailable(settings, exc) from exc
    log.info("job queued", extra={"job_id": job.id})
    return job


@router.post(
    "",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=JobCreated,
    dependencies=[ApiKeyDep],
    responses={**UNAUTHORIZED, **UNREADABLE, **TOO_LARGE, **QUEUE_FULL, **REDIS_DOWN},
)
def submit_job(
    spec: JobSpec,
    response: Response,
    session: SessionDep,
    queue: QueueDep,
    settings: SettingsDep,
    idempotency_key: Annotated[str | None, Header(max_length=255)] = None,
) -> JobCreated:
    """Queue a training job. The same ``Idempotency-Key`` with the same body returns the same job."""
    _check_limits(spec, settings)
    _check_warm_start(session, spec)
    spec_json = spec.model_dump(mode="json")
    job = jobs.job_by_idempotency_key(session, idempotency_key) if idempotency_key else None
    if job is None:
        job = _create_and_enqueue(session, queue, settings, spec, spec_json, idempotency_key)
    if job.spec_sha256 != jobs.spec_sha256(spec_json):
        raise RequestValidationError([{
            "loc": ("header", "idempotency-key"),
            "type": "idempotency_key_reused",
            "msg": f"this Idempotency-Key was used for job {job.id} with a different body; "
                   "use a new key for a new job",
        }])  # fmt: skip
    response.headers["Location"] = f"/jobs/{job.id}"
    return JobCreated.model_validate(job)


@router.get("", response_model=JobList)
def list_jobs(
    session: ReadSessionDep,
    status_: Annotated[JobStatus | None, Query(alias="status")] = None,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    offset: Annotated[int, Query(ge=0, le=MAX_OFFSET)] = 0,
) -> JobList:
    """Jobs, newest first, optionally only those with one status."""
    rows, total = jobs.list_jobs(session, status_, limit, offset)
    return JobList(items=[JobOut.model_validate(j) for j in rows], total=total, limit=limit, offset=offset)


@router.get("/{job_id}", response_model=JobOut, responses=NOT_FOUND)
def get_job(job_id: str, session: ReadSessionDep) -> JobOut:
    return JobOut.model_validate(_get_job(session, job_id))


@router.post(
    "/{job_id}/cancel",
    response_model=JobOut,
    dependencies=[ApiKeyDep],
    responses={**UNAUTHORIZED, **NOT_FOUND, **conflict("the job already finished")},
)
def cancel_job(job_id: str, session: SessionDep, queue: QueueDep) -> JobOut:
    """Stop a queued or running job (a running one stops at its next heartbeat)."""
    job = _get_job(session, job_id)
    if not jobs.cancel(session, job):
        raise HTTPException(status.HTTP_409_CONFLICT, f"job {job_id} is already {job.status}")
    session.commit()
    log.info("job cancelled", extra={"job_id": job_id})
    return JobOut.model_validate(job)


@router.get(
    "/{job_id}/recording.mcap",
    response_class=Response,
    dependencies=[ApiKeyDep],
    responses={
        **UNAUTHORIZED, **NOT_FOUND, **conflict("the job has not succeeded yet"),
        200: {"content": {"application/octet-stream": {}}},
    },
)  # fmt: skip
def get_recording(job_id: str, session: ReadSessionDep) -> Response:
    """The job's evaluation episodes as MCAP (Foxglove JSON schemas)."""
    job = _get_job(session, job_id)
    artifact = get_artifact(session, job_id, "recording.mcap")
    if artifact is None:
        if job.status in (JobStatus.queued, JobStatus.running):
            raise HTTPException(status.HTTP_409_CONFLICT, f"job {job_id} is {job.status}; its recording comes when it succeeds")
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"job {job_id} {job.status} without a recording")
    return Response(
        artifact.data,
        media_type=artifact.media_type,
        headers={
            "Content-Disposition": f'attachment; filename="{job_id}.mcap"',
            "ETag": f'"{artifact.sha256}"',
        },
    )
