"""The Redis queue of training jobs. The registry row is the job's truth; the RQ job only carries
its id to a worker."""

from __future__ import annotations

from dataclasses import dataclass

from redis import Redis
from redis.exceptions import RedisError
from rq import Queue
from rq.exceptions import NoSuchJobError
from rq.job import Job as RQJob
from rq.job import JobStatus as RQJobStatus

from services.registry.admission import QueueUnavailable
from services.registry.tables import Job
from services.settings import Settings

TASK = "worker.tasks.run_job"  # by name, so the API never imports the training code
_RQ_FINAL = (RQJobStatus.FINISHED, RQJobStatus.FAILED, RQJobStatus.STOPPED, RQJobStatus.CANCELED)


def redis_connection(settings: Settings, socket_timeout_s: float | None = None) -> Redis:
    """A connection that reconnects by itself once Redis is back. The API passes a socket timeout
    so a hung Redis costs a request seconds, not forever; workers leave it to RQ, whose blocking
    dequeue sets its own."""
    return Redis.from_url(
        settings.redis_url,
        socket_connect_timeout=5,
        socket_timeout=socket_timeout_s,
        health_check_interval=30,
    )


def job_queue(settings: Settings, connection: Redis) -> Queue:
    return Queue(settings.queue_name, connection=connection)


def rq_job_id(job: Job) -> str:
    """One RQ job per attempt: a retry after a dead worker gets a fresh one."""
    return f"{job.id}-{job.attempt}"


def enqueue(queue: Queue, settings: Settings, job: Job) -> None:
    budget = job.spec["budget"]
    queue.enqueue(
        TASK,
        job.id,
        job_id=rq_job_id(job),
        job_timeout=settings.job_timeout_s(budget["max_seconds"], job.spec["eval_episodes"]),
        result_ttl=24 * 3600,
        failure_ttl=7 * 24 * 3600,
        description=f"handeye job {job.id} attempt {job.attempt + 1}",
    )


@dataclass(frozen=True)
class RQJobQueue:
    """This queue as job admission takes it (``services.registry.admission.JobQueue``): Redis
    errors become QueueUnavailable, which the registry layer knows without knowing Redis."""

    queue: Queue
    settings: Settings

    def ping(self) -> None:
        try:
            self.queue.connection.ping()
        except RedisError as exc:
            raise QueueUnavailable(str(exc)) from exc

    def put(self, job: Job) -> None:
        try:
            enqueue(self.queue, self.settings, job)
        except RedisError as exc:
            raise QueueUnavailable(str(exc)) from exc


def is_enqueued(queue: Queue, job: Job) -> bool:
    """Whether Redis still holds a live RQ job for this queued job (it is lost if Redis was
    flushed or restarted without persistence, or if the enqueue itself failed)."""
    try:
        rq_job = RQJob.fetch(rq_job_id(job), connection=queue.connection)
    except NoSuchJobError:
        return False
    return rq_job.get_status() not in _RQ_FINAL
