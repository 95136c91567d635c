"""``/jobs``: submit, list, inspect and cancel training jobs; download a job's recording."""

from __future__ import annotations

import logging
from typing import Annotated

from fastapi import APIRouter, Header, HTTPException, Query, Response, status
from fastapi.exceptions import RequestValidationError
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
from services.learning.policy import policy_file_problem
from services.learning.warm_start import warm_start_problem
from services.registry import admission, jobs
from services.registry.db import redacted
from services.registry.tables import Job, JobStatus, Model
from services.registry.trained_models import (
    SpecUnreadable,
    WeightsCorrupt,
    get_artifact,
    get_model,
    load_weights,
    model_spec,
)
from services.settings import Settings
from services.spec import JobSpec
from services.task.env import box_out_of_reach
from worker.queue import RQJobQueue

router = APIRouter(prefix="/jobs", tags=["jobs"], responses=INVALID)
log = logging.getLogger("handeye.api")


def _check_limits(spec: JobSpec, settings: Settings) -> None:
    """The service's own ceilings on a spec, reported like the spec's own validation errors."""
    limits = (
        ("budget", "max_episodes", spec.budget.max_episodes, settings.max_episodes, "HANDEYE_MAX_EPISODES"),
        ("budget", "max_seconds", spec.budget.max_seconds, settings.max_seconds, "HANDEYE_MAX_SECONDS"),
        ("eval_episodes", None, spec.eval_episodes, settings.max_eval_episodes, "HANDEYE_MAX_EVAL_EPISODES"),
    )
    errors = []
    for group, name, value, ceiling, env in limits:
        if value > ceiling:
            loc = ("body", group, name) if name else ("body", group)
            errors.append(
                {
                    "loc": loc,
                    "type": "less_than_equal",
                    "msg": f"Input should be less than or equal to {_number(ceiling)}, this service's "
                    f"limit ({env}); got {_number(value)}",
                    "allowed": f"{name or group} <= {_number(ceiling)} ({env})",
                }
            )
    if errors:
        raise RequestValidationError(errors)


def _number(value: float) -> str:
    """1,048,576 for an int (not 1.04858e+06), the shortest exact form for a float."""
    return f"{value:,}" if isinstance(value, int) else f"{value:g}"


def _check_reachable(spec: JobSpec) -> None:
    """A target box the arm cannot reach fails here with the arm, the corner and the reason, not in
    the worker: the spec's own box, or the paper's box on the arm's placement for it (every UR10 and
    UR10e box; services/robot/workspace.py says which the smaller arms reach)."""
    if spec.target_box_m is None and spec.robot == "ur10" and spec.kinematics is None:
        return  # the paper's arm on the paper's boxes: the base was placed for all of them
    problem = box_out_of_reach(spec)
    if not problem:
        return
    arm = spec.arm()
    if spec.target_box_m is not None:
        field, msg = (
            "target_box_m",
            (
                f"the {arm.label} cannot reach this target box with the needle vertical: {problem} "
                "(base frame)"
            ),
        )
    else:
        field, msg = (
            "robot",
            (
                f"the {arm.label} cannot work the paper's {spec.dimension}-D box with the needle vertical: "
                f"{problem} (base frame, on its placement for that box); give target_box_m, a box "
                f"within its {arm.reach_m:g} m reach, or another dimension"
            ),
        )
    raise RequestValidationError([{"loc": ("body", field), "type": "value_error", "msg": msg}])


def _check_warm_start(session: Session, spec: JobSpec) -> None:
    """A warm start must name a registered model of ours whose network this job can load."""
    if spec.warm_start is None:
        return
    model_id = spec.warm_start.model_id
    problem = _warm_start_problem(session, get_model(session, model_id), model_id, spec)
    if problem:
        raise RequestValidationError(
            [
                {
                    "loc": ("body", "warm_start", "model_id"),
                    "type": "value_error",
                    "msg": problem,
                }
            ]
        )


def _warm_start_problem(session: Session, model: Model | None, model_id: str, spec: JobSpec) -> str | None:
    if model is None:
        return f"no model with id {model_id!r} is registered (GET /models lists them)"
    try:
        source = model_spec(model)
    except SpecUnreadable as exc:
        return str(exc)
    problem = warm_start_problem(source, spec)
    if problem:
        return f"model {model_id}: {problem}"
    try:  # the worker would load them; corrupt weights fail the job there, so refuse them here
        weights = load_weights(session, model)
    except WeightsCorrupt as exc:
        return f"cannot warm-start from it: {exc}"
    # A hash that matches proves only that the bytes are the ones stored: not that they are a policy.
    not_a_policy = policy_file_problem(weights, model.spec)
    if not_a_policy:
        return (
            f"cannot warm-start from model {model_id}: its stored weights are not a policy file "
            f"({not_a_policy})"
        )
    return None


def _get_job(session, job_id: str) -> Job:
    job = session.get(Job, job_id)
    if job is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no job with id {job_id!r}")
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
    _check_limits(spec, settings)
    _check_reachable(spec)
    _check_warm_start(session, spec)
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
        raise RequestValidationError(
            [
                {
                    "loc": ("header", "idempotency-key"),
                    "type": "idempotency_key_reused",
                    "msg": f"this Idempotency-Key was used for job {exc.job_id} with a different body; "
                    "use a new key for a new job",
                }
            ]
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
