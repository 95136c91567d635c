"""A job's life in the registry: queued → running → succeeded | failed | cancelled.

Every transition out of ``running`` is a conditional UPDATE on (status, attempt), so a worker, the
reaper in another process and a cancel request can race and exactly one of them wins; the losers
see ``False`` and stop. Callers commit.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any, cast

from sqlalchemy import and_, delete, func, or_, select, text, update
from sqlalchemy.engine import CursorResult, Result
from sqlalchemy.orm import Session

from services.registry.tables import Artifact, Job, JobStatus, Model, utcnow


def spec_sha256(spec_json: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(spec_json, sort_keys=True).encode()).hexdigest()


def create_job(
    session: Session, spec_json: dict[str, Any], idempotency_key: str | None, max_attempts: int
) -> Job:
    job = Job(
        status=JobStatus.queued,
        spec=spec_json,
        spec_sha256=spec_sha256(spec_json),
        idempotency_key=idempotency_key,
        attempt=0,
        max_attempts=max_attempts,
    )
    session.add(job)
    session.flush()
    return job


# Any constant shared by every API process admitting jobs into this database.
_PG_ADMISSION_LOCK_KEY = 0x68616E65


def count_queued(session: Session) -> int:
    """Queued jobs now, counted under a lock held to the end of the caller's transaction, so
    concurrent submissions count one another and the queue limit is exact: on SQLite the write
    transaction (BEGIN IMMEDIATE, see db.py) is that lock; PostgreSQL takes an advisory lock."""
    if session.get_bind().dialect.name == "postgresql":
        session.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": _PG_ADMISSION_LOCK_KEY})
    return session.scalar(select(func.count()).where(Job.status == JobStatus.queued)) or 0


def _rows(result: Result[Any]) -> CursorResult[Any]:
    """An UPDATE's or DELETE's result, which is a cursor's (with a rowcount): Session.execute is
    typed for any statement."""
    return cast(CursorResult[Any], result)


def withdraw(session: Session, job_id: str) -> bool:
    """Delete a job that never started (its enqueue failed): as if it had never been submitted."""
    result = _rows(
        session.execute(delete(Job).where(Job.id == job_id, Job.status == JobStatus.queued, Job.attempt == 0))
    )
    return result.rowcount == 1


def job_by_idempotency_key(session: Session, key: str) -> Job | None:
    return session.scalars(select(Job).where(Job.idempotency_key == key)).one_or_none()


def list_jobs(session: Session, status: JobStatus | None, limit: int, offset: int) -> tuple[list[Job], int]:
    query = select(Job)
    if status is not None:
        query = query.where(Job.status == status)
    total = session.scalar(select(func.count()).select_from(query.subquery())) or 0
    rows = session.scalars(query.order_by(Job.created_at.desc(), Job.id).limit(limit).offset(offset)).all()
    return list(rows), total


def _transition(
    session: Session, job_id: str, from_attempt: int, from_status: JobStatus, /, **values
) -> bool:
    where = [Job.id == job_id, Job.status == from_status, Job.attempt == from_attempt]
    result = _rows(
        session.execute(
            update(Job).where(*where).values(**values).execution_options(synchronize_session=False)
        )
    )
    return result.rowcount == 1


def claim(session: Session, job_id: str, worker: str) -> int | None:
    """Mark a queued job running for ``worker``; returns its attempt number, or None if it is not
    queued any more (cancelled meanwhile, or another worker took it)."""
    now = utcnow()
    current = session.scalar(select(Job.attempt).where(Job.id == job_id))
    if current is None:
        return None
    ok = _transition(
        session,
        job_id,
        current,
        JobStatus.queued,
        status=JobStatus.running,
        attempt=current + 1,
        worker=worker,
        started_at=now,
        heartbeat_at=now,
        error=None,
        progress=None,
    )
    return current + 1 if ok else None


def heartbeat(session: Session, job_id: str, attempt: int, progress: dict[str, Any] | None = None) -> bool:
    """Refresh a running job's heartbeat (and progress); False means the job is no longer this
    attempt's to run (cancelled, or failed by the reaper) and the worker should stop."""
    values: dict[str, Any] = {"heartbeat_at": utcnow()}
    if progress is not None:
        values["progress"] = progress
    return _transition(session, job_id, attempt, JobStatus.running, **values)


def fail(session: Session, job_id: str, attempt: int, error: str, frm: JobStatus = JobStatus.running) -> bool:
    return _transition(
        session, job_id, attempt, frm, status=JobStatus.failed, error=error, finished_at=utcnow()
    )


def cancel(session: Session, job: Job) -> bool:
    """Cancel a queued or running job; a running job's worker sees it at its next heartbeat."""
    if job.status not in (JobStatus.queued, JobStatus.running):
        return False
    ok = _transition(
        session,
        job.id,
        job.attempt,
        JobStatus(job.status),
        status=JobStatus.cancelled,
        finished_at=utcnow(),
        error="cancelled by request",
    )
    session.refresh(job)
    return ok


@dataclass
class Registration:
    """What a successful job stores: the model and the job's files."""

    algorithm: str
    dimension: int
    spec: dict[str, Any]
    metrics: dict[str, Any]
    curve: dict[str, Any]
    geometry: dict[str, Any]
    weights: bytes
    artifacts: dict[str, tuple[str, bytes]]  # name -> (media type, content)
    progress: dict[str, Any]
    # The worker always gives one (status ok or unavailable); None stores "never calibrated".
    calibration: dict[str, Any] | None = None


def succeed(
    session: Session, job_id: str, attempt: int, reg: Registration, worker: str | None = None
) -> str | None:
    """Register the model and artifacts and mark the job succeeded, in the caller's transaction;
    returns the model id, or None (nothing written) if the job is no longer this attempt's to end.

    It is, while the attempt runs; and also when the reaper took it meanwhile for a dead worker's
    (a database outage silenced the heartbeat, and the model was finished): failed or queued again
    at this attempt, or running a later one (whose worker stops at its next heartbeat). A trained
    model is never thrown away for a misdiagnosis. A cancelled job, or one another attempt ended,
    is left as it is."""
    ours = or_(
        and_(Job.attempt == attempt, Job.status.in_([JobStatus.running, JobStatus.failed, JobStatus.queued])),
        and_(Job.attempt > attempt, Job.status == JobStatus.running),
    )
    done = {"status": JobStatus.succeeded, "finished_at": utcnow(), "progress": reg.progress, "error": None}
    if worker is not None:
        done["worker"] = worker
    result = _rows(
        session.execute(
            update(Job)
            .where(Job.id == job_id, ours)
            .values(attempt=attempt, **done)
            .execution_options(synchronize_session=False)
        )
    )
    if result.rowcount != 1:
        return None
    model = Model(
        job_id=job_id,
        algorithm=reg.algorithm,
        dimension=reg.dimension,
        spec=reg.spec,
        metrics=reg.metrics,
        curve=reg.curve,
        geometry=reg.geometry,
        calibration=reg.calibration,
        weights=reg.weights,
        weights_sha256=hashlib.sha256(reg.weights).hexdigest(),
        weights_size_bytes=len(reg.weights),
    )
    session.add(model)
    for name, (media_type, data) in reg.artifacts.items():
        session.add(
            Artifact(
                job_id=job_id,
                name=name,
                media_type=media_type,
                data=data,
                sha256=hashlib.sha256(data).hexdigest(),
                size_bytes=len(data),
            )
        )
    session.flush()
    return model.id


@dataclass
class Reaped:
    job_id: str
    requeued: bool
    attempt: int


def reap_stale(session: Session, heartbeat_timeout_s: float, now: datetime | None = None) -> list[Reaped]:
    """Running jobs whose heartbeat is older than the timeout: their worker died (SIGKILL, OOM,
    lost host). Each is queued again if it has attempts left, else failed with the reason."""
    now = now or utcnow()
    cutoff = now - timedelta(seconds=heartbeat_timeout_s)
    stale = session.scalars(
        select(Job).where(Job.status == JobStatus.running, Job.heartbeat_at < cutoff)
    ).all()
    reaped = []
    for job in stale:
        silent_s = (now - job.heartbeat_at).total_seconds() if job.heartbeat_at else float("inf")
        why = (
            f"worker {job.worker} stopped sending heartbeats {silent_s:.0f} s ago (limit "
            f"{heartbeat_timeout_s:g} s) during attempt {job.attempt} of {job.max_attempts}: it "
            "died or lost its database connection (killed, out of memory, host down)"
        )
        if job.attempt < job.max_attempts:
            ok = _transition(
                session,
                job.id,
                job.attempt,
                JobStatus.running,
                status=JobStatus.queued,
                error=f"{why}; queued again",
                heartbeat_at=None,
            )
        else:
            # A job that already had its retry was not saved by one: say so, not "set retries".
            remedy = (
                'Resubmit the job (set "retries": 1 in the spec to retry automatically).'
                if job.max_attempts == 1
                else f"Resubmit the job once the workers' logs say why all {job.max_attempts} of its "
                "attempts died (its retry is spent)."
            )
            ok = _transition(
                session,
                job.id,
                job.attempt,
                JobStatus.running,
                status=JobStatus.failed,
                finished_at=now,
                error=f"{why}. {remedy}",
            )
        if ok:
            reaped.append(Reaped(job.id, job.attempt < job.max_attempts, job.attempt))
    return reaped
