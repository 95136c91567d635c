"""``/jobs``: submit, list, inspect and cancel training jobs; download a job's recording."""

from __future__ import annotations

import logging
from typing import Annotated

from fastapi import APIRouter, Header, HTTPException, Query, Response, status

from api import job_checks
from api.deps import ApiKeyDep, QueueDep, ReadSessionDep, SessionDep, SettingsDep
from api.errors import invalid, quoted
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
from api.schemas.common import MAX_OFFSET
from api.schemas.jobs import JobCreated, JobList, JobOut
from services.registry import admission, jobs
from services.registry.db import redacted
from services.registry.tables import Job, JobStatus
from services.registry.trained_models import get_artifact
from services.settings import Settings
from services.spec import JobSpec
from worker.queue import RQJobQueue

router = APIRouter(prefix="/jobs", tags=["jobs"], responses=INVALID)
log = logging.getLogger("handeye.api")


def _get_job(session, job_id: str) -> Job:
    job = session.get(Job, job_id)
    if job is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no job with id {quoted(job_id)}")
    return job


def _unavailable(settings: Settings, exc: admission.QueueUnavailable) -> HTTPException:
    return HTTPException(
        status.HTTP_503_SERVICE_UNAVAILABLE,
        f"the job queue (Redis at {redacted(settings.redis_url)}) is unreachable ({exc}); no job was "
        f"created, retry in {settings.retry_after_s} s",
        headers={"Retry-After": str(settings.retry_after_s)},
    )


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
    job_checks.check_job(session, spec, settings)
    try:
        admitted = admission.admit(
            session, RQJobQueue(queue, settings), spec, idempotency_key, settings.max_queued_jobs
        )
    except admission.QueueUnavailable as exc:
        raise _unavailable(settings, exc) from exc
    except admission.QueueFull as exc:
        raise HTTPException(
            status.HTTP_429_TOO_MANY_REQUESTS,
            f"{exc.queued} jobs are queued, this service's limit (HANDEYE_MAX_QUEUED_JOBS="
            f"{exc.limit}); retry once some have started",
            headers={"Retry-After": str(settings.retry_after_s)},
        ) from exc
    except admission.IdempotencyKeyReused as exc:
        raise invalid(
            ("header", "idempotency-key"),
            f"this Idempotency-Key was used for job {exc.job_id} with a different body; "
            "use a new key for a new job",
            "idempotency_key_reused",
        ) from exc
    if admitted.queued_now:
        log.info("job queued", extra={"job_id": admitted.job.id})
    response.headers["Location"] = f"/jobs/{admitted.job.id}"
    return JobCreated.model_validate(admitted.job)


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
        **UNAUTHORIZED,
        **NOT_FOUND,
        **conflict("the job has not succeeded yet"),
        200: {"content": {"application/octet-stream": {}}},
    },
)
def get_recording(job_id: str, session: ReadSessionDep) -> Response:
    """The job's evaluation episodes as MCAP (Foxglove JSON schemas)."""
    job = _get_job(session, job_id)
    artifact = get_artifact(session, job_id, "recording.mcap")
    if artifact is None:
        if job.status in (JobStatus.queued, JobStatus.running):
            raise HTTPException(
                status.HTTP_409_CONFLICT,
                f"job {job_id} is {job.status}; its recording comes when it succeeds",
            )
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"job {job_id} {job.status} without a recording")
    return Response(
        artifact.data,
        media_type=artifact.media_type,
        headers={
            "Content-Disposition": f'attachment; filename="{job_id}.mcap"',
            "ETag": f'"{artifact.sha256}"',
        },
    )
