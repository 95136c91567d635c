"""Job admission (services/registry/admission.py) against a queue that fails on purpose: a job is
in both the registry and the queue, or in neither, whichever step fails; and the registry's count
of queued jobs against threads racing to admit (SQLite and PostgreSQL). The HTTP answers for these
refusals (503, 429, 422) are checked in tests/api/test_jobs.py, tests/api/test_request_limits.py
and tests/e2e/test_process_faults.py."""

from __future__ import annotations

import threading

import pytest
from sqlalchemy import func, select

from services.registry import admission, jobs
from services.registry.db import make_engine, make_sessionmaker
from services.registry.migrate import upgrade
from services.registry.tables import Job
from services.spec import JobSpec
from tests.jobs import TINY_JOB

SPEC = JobSpec.model_validate(TINY_JOB)


class FakeQueue:
    """A queue that records what it was given and fails where it is told to."""

    def __init__(self, ping_fails: bool = False, put_fails: bool = False):
        self.ping_fails, self.put_fails = ping_fails, put_fails
        self.put_ids: list[str] = []

    def ping(self) -> None:
        if self.ping_fails:
            raise admission.QueueUnavailable("connection refused")

    def put(self, job: Job) -> None:
        if self.put_fails:
            raise admission.QueueUnavailable("connection reset")
        self.put_ids.append(job.id)


@pytest.fixture
def sessions(tmp_path):
    engine = make_engine(f"sqlite:///{tmp_path / 'a.sqlite3'}")
    upgrade(engine)
    yield make_sessionmaker(engine)
    engine.dispose()


def _jobs(sessions) -> int:
    with sessions() as session:
        return session.scalar(select(func.count()).select_from(Job))


def test_a_queue_that_fails_after_the_ping_leaves_no_job_behind(sessions):
    queue = FakeQueue(put_fails=True)
    with sessions() as session, pytest.raises(admission.QueueUnavailable, match="connection reset"):
        admission.admit(session, queue, SPEC, None, max_queued_jobs=10)
    assert _jobs(sessions) == 0


def test_a_queue_down_is_refused_before_anything_is_written(sessions):
    with sessions() as session, pytest.raises(admission.QueueUnavailable, match="connection refused"):
        admission.admit(session, FakeQueue(ping_fails=True), SPEC, None, max_queued_jobs=10)
    assert _jobs(sessions) == 0


def test_a_full_queue_names_the_count_and_the_limit(sessions):
    queue = FakeQueue()
    with sessions() as session:
        admission.admit(session, queue, SPEC, None, max_queued_jobs=1)
        with pytest.raises(admission.QueueFull) as refused:
            admission.admit(session, queue, SPEC, None, max_queued_jobs=1)
    assert (refused.value.queued, refused.value.limit) == (1, 1)
    assert _jobs(sessions) == len(queue.put_ids) == 1


def test_an_idempotency_key_returns_its_job_once_queued_and_refuses_another_spec(sessions):
    queue = FakeQueue()
    with sessions() as session:
        first = admission.admit(session, queue, SPEC, "key-1", max_queued_jobs=10)
        again = admission.admit(session, queue, SPEC, "key-1", max_queued_jobs=10)
        with pytest.raises(admission.IdempotencyKeyReused) as reused:
            admission.admit(session, queue, SPEC.model_copy(update={"seed": 1}), "key-1", max_queued_jobs=10)
    assert first.queued_now and not again.queued_now and again.job.id == first.job.id
    assert reused.value.job_id == first.job.id
    assert queue.put_ids == [first.job.id] and _jobs(sessions) == 1


# -- the count and the insert against concurrent admissions ----------------------------------------


@pytest.fixture(params=["sqlite", "postgresql"])
def database_url(request, tmp_path) -> str:
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'r.sqlite3'}"
    return request.getfixturevalue("pg_url")


def test_concurrent_submissions_never_pass_the_queue_limit(database_url):
    """Twelve threads, each with its own connection, race to admit jobs into a queue of five."""
    engine = make_engine(database_url)
    upgrade(engine)
    sessions = make_sessionmaker(engine)
    admitted, barrier = [], threading.Barrier(12)

    def submit() -> None:
        barrier.wait()
        with sessions() as session:
            if jobs.count_queued(session) < 5:
                admitted.append(jobs.create_job(session, TINY_JOB, None, 1).id)
            session.commit()

    threads = [threading.Thread(target=submit) for _ in range(12)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    with sessions() as session:
        assert jobs.count_queued(session) == len(admitted) == 5
    engine.dispose()
