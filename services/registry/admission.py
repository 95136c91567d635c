"""Admitting a job: a new queued job exists both in the registry and on the queue, or in neither.

The registry row is the job's truth and the queue only carries its id to a worker, so the row is
written first and taken back if the queue refuses it. The queue is whatever the caller passes
(RQ on Redis in the service, ``worker.queue.RQJobQueue``): storage knows no Redis. Callers map
the exceptions below to their own answers (the API: 503, 429 and 422); nothing here is HTTP.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from services.registry import jobs
from services.registry.tables import Job
from services.spec import JobSpec


class QueueUnavailable(RuntimeError):
    """The queue cannot take a job now (its server is unreachable); no job was admitted."""


class QueueFull(Exception):
    """As many jobs are queued as the service allows; no job was admitted."""

    def __init__(self, queued: int, limit: int) -> None:
        super().__init__(f"{queued} jobs are queued, the limit is {limit}")
        self.queued, self.limit = queued, limit


class IdempotencyKeyReused(Exception):
    """The idempotency key was first used for another job, with a different spec."""

    def __init__(self, job_id: str) -> None:
        super().__init__(f"the idempotency key was used for job {job_id} with a different spec")
        self.job_id = job_id


class JobQueue(Protocol):
    """Where admitted jobs wait for a worker. Both methods raise QueueUnavailable on failure."""

    def ping(self) -> None:
        """Check that the queue is reachable now, before anything is written."""

    def put(self, job: Job) -> None:
        """Hand the job to a worker."""


@dataclass(frozen=True)
class Admitted:
    job: Job
    queued_now: bool  # False: the job an earlier request with the same idempotency key made


def admit(
    session: Session, queue: JobQueue, spec: JobSpec, idempotency_key: str | None, max_queued_jobs: int
) -> Admitted:
    """The job for this spec: the one the key already names, or a new one, queued and committed.

    The same key with the same spec returns the same job, however often and however concurrently
    it is submitted; the same key with another spec raises IdempotencyKeyReused.
    """
    spec_json = spec.model_dump(mode="json")
    job = jobs.job_by_idempotency_key(session, idempotency_key) if idempotency_key else None
    if job is None:
        admitted = _create_and_enqueue(
            session, queue, spec_json, idempotency_key, 1 + spec.retries, max_queued_jobs
        )
    else:
        admitted = Admitted(job, queued_now=False)
    if admitted.job.spec_sha256 != jobs.spec_sha256(spec_json):
        raise IdempotencyKeyReused(admitted.job.id)
    return admitted


def _create_and_enqueue(
    session: Session,
    queue: JobQueue,
    spec_json: dict[str, Any],
    idempotency_key: str | None,
    max_attempts: int,
    max_queued_jobs: int,
) -> Admitted:
    queue.ping()  # the queue known down: refuse before anything is written
    queued = jobs.count_queued(session)  # under the admission lock, to the commit below
    if queued >= max_queued_jobs:
        raise QueueFull(queued, max_queued_jobs)
    try:
        job = jobs.create_job(session, spec_json, idempotency_key, max_attempts)
        session.commit()
    except IntegrityError:  # the same key, submitted concurrently: the other request won
        session.rollback()
        winner = jobs.job_by_idempotency_key(session, idempotency_key) if idempotency_key else None
        assert winner is not None, "a new job row can only clash on its idempotency key"
        return Admitted(winner, queued_now=False)
    try:
        queue.put(job)
    except QueueUnavailable:
        # The queue went away since the ping: take the row back, so the refusal leaves no job
        # behind (if the job did reach the queue, its worker finds no row and skips it).
        jobs.withdraw(session, job.id)
        session.commit()
        raise
    return Admitted(job, queued_now=True)
