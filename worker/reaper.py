"""The reaper: fails (or queues again) running jobs whose worker went silent, and re-enqueues
queued jobs whose RQ job was lost. Every worker and every API process runs one; the registry's
conditional updates make concurrent reapers harmless. A worker's reaper also registers the models
it kept on disk while the database was out (services/registry/pending.py), before it reaps, so
their jobs succeed rather than being taken for a dead worker's."""

from __future__ import annotations

import logging
import threading
from datetime import timedelta
from pathlib import Path

from redis.exceptions import RedisError
from rq import Queue
from sqlalchemy import select
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from services.registry.jobs import reap_stale
from services.registry.pending import register_pending
from services.registry.tables import Job, JobStatus, utcnow
from services.settings import Settings
from worker.queue import enqueue, is_enqueued

log = logging.getLogger("handeye.reaper")


def reap_once(sessions: sessionmaker[Session], queue: Queue, settings: Settings) -> None:
    with sessions() as session:
        reaped = reap_stale(session, settings.heartbeat_timeout_s)
        session.commit()
    for r in reaped:
        if r.requeued:
            log.warning("worker died; job queued again", extra={"job_id": r.job_id, "attempt": r.attempt})
        else:
            log.error("worker died; job failed", extra={"job_id": r.job_id, "attempt": r.attempt})
    # Queued jobs without a live RQ job get one: this enqueues the jobs just queued again above,
    # and any whose RQ job Redis lost. Young jobs are left alone: the API is enqueueing them.
    cutoff = utcnow() - timedelta(seconds=settings.heartbeat_timeout_s)
    with sessions() as session:
        waiting = session.scalars(
            select(Job).where(Job.status == JobStatus.queued, Job.created_at < cutoff)
        ).all()
    for job in waiting:
        if not is_enqueued(queue, job):
            enqueue(queue, settings, job)
            log.warning("queued job had no RQ job; enqueued again", extra={"job_id": job.id})


class Reaper(threading.Thread):
    THREAD_NAME = "handeye-reaper"

    def __init__(
        self,
        sessions: sessionmaker[Session],
        queue: Queue,
        settings: Settings,
        kept_models: Path | None = None,
    ):
        """``kept_models``: the data directory whose pending/ models this process registers (a
        worker's own; the API's reaper has none)."""
        super().__init__(name=self.THREAD_NAME, daemon=True)
        self.sessions, self.queue, self.settings = sessions, queue, settings
        self.kept_models = kept_models
        self._stopping = threading.Event()

    def run(self) -> None:
        while not self._stopping.wait(self.settings.reaper_interval_s):
            try:
                if self.kept_models is not None:
                    register_pending(self.sessions, self.kept_models)
                reap_once(self.sessions, self.queue, self.settings)
            except (SQLAlchemyError, RedisError) as exc:  # a blip must not end the reaper
                log.warning("reaper pass failed: %s", exc)

    def stop(self) -> None:
        self._stopping.set()
