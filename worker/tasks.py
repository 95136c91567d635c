"""``run_job``: the RQ task. A queued job id in, a trained and registered model out.

The job runs in the worker process itself (RQ's SimpleWorker, see ``worker/__main__.py``), so
torch is never used across a fork. A heartbeat thread writes the latest progress and a fresh
heartbeat every ``heartbeat_s``; when the registry says the job is no longer this attempt's
(cancelled, or failed by the reaper) the thread flags it and training stops at the next rollout.
"""

from __future__ import annotations

import io
import logging
import os
import socket
import threading
import time
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

import torch
from rq.timeouts import JobTimeoutException
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session, sessionmaker

from services.learning.learners import load_policy
from services.learning.policy import Policy
from services.learning.records import Progress
from services.learning.training import train
from services.registration import finish
from services.registry import jobs
from services.registry.db import make_engine, make_sessionmaker
from services.registry.pending import Pending, keep, succeed_with
from services.registry.tables import Job
from services.registry.trained_models import get_model, load_weights
from services.settings import Settings, get_settings
from services.spec import JobSpec

log = logging.getLogger("handeye.worker")


@cache
def _sessions(database_url: str, busy_timeout_s: float) -> sessionmaker[Session]:
    return make_sessionmaker(make_engine(database_url, busy_timeout_s))


def worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


class Heartbeat(threading.Thread):
    def __init__(self, sessions: sessionmaker[Session], job_id: str, attempt: int, interval_s: float):
        super().__init__(name=f"heartbeat-{job_id}", daemon=True)
        self.sessions, self.job_id, self.attempt, self.interval_s = sessions, job_id, attempt, interval_s
        self.lost = threading.Event()  # the job is no longer ours: stop training
        self._done = threading.Event()
        self._wake = threading.Event()
        self._progress: dict[str, Any] | None = None

    def report(self, progress: Progress) -> None:
        self._progress = progress.model_dump()
        self._wake.set()

    def should_stop(self) -> bool:
        return self.lost.is_set()

    def run(self) -> None:
        while not self._done.is_set():
            progress, self._progress = self._progress, None
            try:
                with self.sessions() as session:
                    ours = jobs.heartbeat(session, self.job_id, self.attempt, progress)
                    session.commit()
                if not ours:
                    self.lost.set()
                    return
            except Exception as exc:  # a database blip: keep training, try again next beat
                log.warning("heartbeat failed: %s", exc, extra={"job_id": self.job_id})
            self._wake.wait(self.interval_s)
            self._wake.clear()

    def stop(self) -> None:
        self._done.set()
        self._wake.set()
        self.join(timeout=10)


def run_job(job_id: str) -> str | None:
    """Train, evaluate, record and register one job; returns the model id (None if skipped)."""
    settings = get_settings()
    sessions = _sessions(settings.database_url, settings.sqlite_busy_timeout_s)
    with sessions() as session:
        attempt = jobs.claim(session, job_id, worker_name())
        session.commit()
        job = session.get(Job, job_id)
    if attempt is None or job is None:
        log.info("job is not queued any more; skipped", extra={"job_id": job_id})
        return None
    log.info("job started", extra={"job_id": job_id, "attempt": attempt, "worker": worker_name()})
    beat = Heartbeat(sessions, job_id, attempt, settings.heartbeat_s)
    beat.start()
    try:
        torch.set_num_threads(1)
        spec = JobSpec.model_validate(job.spec)
        init = _warm_start_policy(sessions, spec)
        result = train(spec, progress=beat.report, should_stop=beat.should_stop, init=init)
        if beat.should_stop():
            log.info("job stopped: cancelled or reaped", extra={"job_id": job_id})
            return None
        registration = finish(job_id, spec, result, settings, reraise=(JobTimeoutException,))
        outcome = register(sessions, Pending(job_id, attempt, worker_name(), registration), settings)
    except BaseException as exc:
        _record_failure(sessions, job_id, attempt, _reason(exc, settings, job.spec))
        log.exception("job failed", extra={"job_id": job_id})
        raise
    finally:
        beat.stop()
    if outcome.kept is not None:
        return None
    if outcome.model_id is None:
        log.info(
            "trained, but the job was cancelled or reaped meanwhile; nothing registered",
            extra={"job_id": job_id},
        )
        return None
    log.info(
        "job succeeded",
        extra={
            "job_id": job_id,
            "model_id": outcome.model_id,
            "success_rate": result.metrics["success_rate"],
        },
    )
    return outcome.model_id


@dataclass(frozen=True)
class Outcome:
    """What became of a trained model: registered (``model_id``), kept on disk for a database that
    did not take it (``kept``, its file), or neither: the job was no longer this attempt's."""

    model_id: str | None = None
    kept: Path | None = None


def register(sessions: sessionmaker[Session], pending: Pending, settings: Settings) -> Outcome:
    """Register the trained model (see :class:`Outcome`). A database that does not answer is
    retried with backoff for HANDEYE_REGISTRATION_RETRY_S (the heartbeat goes on trying too);
    after that the model is kept in the data directory's pending/ folder, which this worker's
    reaper thread registers from once the database is back
    (services/registry/pending.py). Either way no trained model is lost."""
    deadline = time.monotonic() + settings.registration_retry_s
    pause_s = 0.5
    while True:
        try:
            return Outcome(model_id=succeed_with(sessions, pending))
        except OperationalError as exc:  # refused, cut, read-only or locked: the database, not us
            if time.monotonic() + pause_s > deadline:
                path = keep(settings.data_dir, pending)
                log.warning(
                    "the database did not take the model for %.0f s (%s); kept in %s, registered "
                    "when the database is back",
                    settings.registration_retry_s,
                    type(exc).__name__,
                    path,
                    extra={"job_id": pending.job_id},
                )
                return Outcome(kept=path)
            log.warning(
                "registering the model failed (%s); retrying in %.1f s",
                type(exc).__name__,
                pause_s,
                extra={"job_id": pending.job_id},
            )
            time.sleep(pause_s)
            pause_s = min(2 * pause_s, 10.0)


def _record_failure(sessions: sessionmaker[Session], job_id: str, attempt: int, reason: str) -> None:
    """Fail the job with the reason; when the database is out too, say so and leave the job to the
    reaper (it is failed, or queued again, once its heartbeat is old and the database is back)."""
    try:
        with sessions() as session:
            jobs.fail(session, job_id, attempt, reason)
            session.commit()
    except OperationalError as exc:
        log.error(
            "could not record the job's failure (%s: database unreachable); the reaper will",
            type(exc).__name__,
            extra={"job_id": job_id},
        )


def _warm_start_policy(sessions: sessionmaker[Session], spec: JobSpec) -> Policy | None:
    """The registered policy a warm-started job begins from (its weights' sha256 checked)."""
    if spec.warm_start is None:
        return None
    model_id = spec.warm_start.model_id
    with sessions() as session:
        model = get_model(session, model_id)
        if model is None:
            raise LookupError(f"warm_start.model_id {model_id!r}: no such model in the registry (deleted?)")
        weights = load_weights(session, model)
    return load_policy(io.BytesIO(weights))


def _reason(exc: BaseException, settings: Settings, spec: dict[str, Any]) -> str:
    if isinstance(exc, JobTimeoutException):
        limit_s = settings.job_timeout_s(spec["budget"]["max_seconds"], spec["eval_episodes"])
        return (
            f"the job ran past its hard limit of {limit_s} s (budget.max_seconds plus "
            "HANDEYE_JOB_TIMEOUT_MARGIN_S for evaluation, recording and calibration); lower "
            "eval_episodes or HANDEYE_CALIBRATION_TARGETS, or raise HANDEYE_JOB_TIMEOUT_MARGIN_S"
        )
    if isinstance(exc, (KeyboardInterrupt, SystemExit)):
        return "the worker was shut down mid-job (SIGINT or SIGTERM); resubmit the job"
    if isinstance(exc, MemoryError):
        return (
            "the worker ran out of memory; lower the algorithm's n_envs (ppo.n_envs, sb3.<peer>.n_envs) "
            "or ppo.rollout_steps"
        )
    return f"{type(exc).__name__}: {exc} (the worker log has the traceback under this job id)"
