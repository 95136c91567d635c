"""The registry on real SQLite and PostgreSQL: migrations make exactly the mapped schema, SQLite runs
in WAL mode, transitions are conditional, the reaper fails or requeues silent jobs, weights are
checked against their sha256."""

from __future__ import annotations

from datetime import timedelta

import pytest
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import inspect, text, update

from services.registry import jobs
from services.registry.db import make_engine, make_sessionmaker
from services.registry.migrate import alembic_config, current_revision, head_revision, upgrade
from services.registry.tables import Base, Job, JobStatus, Model, utcnow
from services.registry.trained_models import WeightsCorrupt, get_model, load_weights

SPEC = {"dimension": 1, "budget": {"max_seconds": 60, "max_episodes": 10}, "eval_episodes": 10}


@pytest.fixture(params=["sqlite", "postgresql"])
def engine(request, tmp_path):
    url = (
        f"sqlite:///{tmp_path / 'r.sqlite3'}"
        if request.param == "sqlite"
        else request.getfixturevalue("pg_url")
    )
    engine = make_engine(url)
    upgrade(engine)
    yield engine
    engine.dispose()


@pytest.fixture
def sessions(engine):
    return make_sessionmaker(engine)


def test_migrations_make_exactly_the_mapped_schema(engine):
    assert current_revision(engine) == head_revision()
    with engine.connect() as connection:
        diff = compare_metadata(MigrationContext.configure(connection), Base.metadata)
    assert diff == []
    assert {"jobs", "models", "artifacts", "alembic_version"} <= set(inspect(engine).get_table_names())


def test_upgrade_is_idempotent_and_downgrade_round_trips(engine):
    upgrade(engine)
    with engine.connect() as connection:
        command.downgrade(alembic_config(connection), "base")
        connection.commit()
    assert "jobs" not in inspect(engine).get_table_names()
    upgrade(engine)
    assert "jobs" in inspect(engine).get_table_names()


def test_sqlite_is_wal_with_busy_timeout(tmp_path):
    engine = make_engine(f"sqlite:///{tmp_path / 'w.sqlite3'}", busy_timeout_s=12)
    with engine.connect() as c:
        assert c.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert c.exec_driver_sql("PRAGMA busy_timeout").scalar() == 12000
        assert c.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1


def _running(sessions, max_attempts: int = 1) -> tuple[str, int]:
    with sessions() as s:
        job = jobs.create_job(s, SPEC, None, max_attempts)
        s.commit()
        attempt = jobs.claim(s, job.id, "host:1")
        s.commit()
    assert attempt is not None
    return job.id, attempt


def test_ids_are_random_hex(sessions):
    with sessions() as s:
        ids = {jobs.create_job(s, SPEC, None, 1).id for _ in range(20)}
        s.commit()
    assert len(ids) == 20 and all(len(i) == 32 and int(i, 16) >= 0 for i in ids)


def test_claim_once_and_transitions_are_conditional(sessions):
    job_id, attempt = _running(sessions)
    assert attempt == 1
    with sessions() as s:
        assert jobs.claim(s, job_id, "other:2") is None  # already running
        assert jobs.heartbeat(s, job_id, attempt, {"episodes": 5})
        job = s.get(Job, job_id)
        assert jobs.cancel(s, job)
        s.commit()
        # The worker's next beat and its late success both lose to the cancel.
        assert not jobs.heartbeat(s, job_id, attempt)
        assert not jobs.fail(s, job_id, attempt, "late")
        s.commit()
        assert s.get(Job, job_id).status == JobStatus.cancelled


def test_reaper_fails_a_silent_job_with_a_reason(sessions):
    job_id, attempt = _running(sessions)
    with sessions() as s:
        assert jobs.reap_stale(s, heartbeat_timeout_s=30) == []  # fresh heartbeat: left alone
        reaped = jobs.reap_stale(s, heartbeat_timeout_s=30, now=utcnow() + timedelta(seconds=31))
        s.commit()
        job = s.get(Job, job_id)
    assert [r.job_id for r in reaped] == [job_id] and not reaped[0].requeued
    assert job.status == JobStatus.failed and job.finished_at is not None
    assert "heartbeat" in job.error and "host:1" in job.error and '"retries": 1' in job.error
    with sessions() as s:
        assert not jobs.heartbeat(s, job_id, attempt)  # the dead worker, were it alive, stops


def test_reaper_requeues_once_when_attempts_remain(sessions):
    job_id, _ = _running(sessions, max_attempts=2)
    later = utcnow() + timedelta(seconds=100)
    with sessions() as s:
        (r,) = jobs.reap_stale(s, 30, now=later)
        s.commit()
        assert r.requeued and s.get(Job, job_id).status == JobStatus.queued
        assert jobs.claim(s, job_id, "host:2") == 2
        s.commit()
        (r,) = jobs.reap_stale(s, 30, now=later + timedelta(seconds=100))
        s.commit()
        assert not r.requeued and s.get(Job, job_id).status == JobStatus.failed
        # Issue 24, 9: a job that had its retry is not told to set retries.
        error = s.get(Job, job_id).error
        assert "retries" not in error and "all 2 of its attempts died" in error, error


def _registration(weights: bytes = b"w") -> jobs.Registration:
    return jobs.Registration(
        algorithm="ppo",
        dimension=1,
        spec=SPEC,
        metrics={"success_rate": 1.0},
        curve={},
        geometry={},
        weights=weights,
        artifacts={"recording.mcap": ("application/octet-stream", b"m")},
        progress={"episodes": 3},
    )


def test_a_model_finished_after_its_job_was_reaped_still_succeeds_it(sessions):
    """Issue 24, 3: a database outage silences a finishing job's heartbeat; once the database is
    back a reaper may take the job for a dead worker's before the model is registered. The model
    wins: failed or queued again at its attempt, or running a later one, the job succeeds with it.
    A cancel, or another attempt's success, is never overturned."""
    later = utcnow() + timedelta(seconds=100)
    failed_id, attempt = _running(sessions)
    requeued_id, _ = _running(sessions, max_attempts=2)
    retried_id, _ = _running(sessions, max_attempts=2)
    with sessions() as s:
        assert len(jobs.reap_stale(s, 30, now=later)) == 3  # failed, queued, queued
        assert jobs.claim(s, retried_id, "host:2") == 2
        s.commit()
        for job_id in (failed_id, requeued_id, retried_id):
            assert jobs.succeed(s, job_id, attempt, _registration(), "host:1") is not None, job_id
        s.commit()
        for job_id in (failed_id, requeued_id, retried_id):
            job = s.get(Job, job_id)
            s.refresh(job)
            assert (job.status, job.attempt, job.worker, job.error) == (
                JobStatus.succeeded,
                1,
                "host:1",
                None,
            )
            assert job.model_id is not None and job.progress == {"episodes": 3}
        assert jobs.claim(s, requeued_id, "host:3") is None  # the requeue's RQ job finds it done
        assert not jobs.heartbeat(s, retried_id, 2)  # the second attempt's worker stops

    cancelled_id, attempt = _running(sessions)
    done_id, _ = _running(sessions, max_attempts=2)
    with sessions() as s:
        assert jobs.cancel(s, s.get(Job, cancelled_id))
        jobs.reap_stale(s, 30, now=later)
        assert jobs.claim(s, done_id, "host:2") == 2
        assert jobs.succeed(s, done_id, 2, _registration(), "host:2") is not None
        s.commit()
        assert jobs.succeed(s, cancelled_id, attempt, _registration()) is None
        assert jobs.succeed(s, done_id, attempt, _registration()) is None  # attempt 2's model stays
        s.commit()
        assert s.get(Job, cancelled_id).status == JobStatus.cancelled
        assert s.get(Job, done_id).attempt == 2


def _register(sessions, weights: bytes) -> str:
    job_id, attempt = _running(sessions)
    reg = _registration(weights)
    with sessions() as s:
        model_id = jobs.succeed(s, job_id, attempt, reg)
        s.commit()
        assert s.get(Job, job_id).model_id == model_id
        assert jobs.succeed(s, job_id, attempt, reg) is None  # a second success writes nothing
    assert model_id is not None
    return model_id


def test_weights_checked_on_every_load(sessions):
    model_id = _register(sessions, b"\x00weights\xff" * 100)
    with sessions() as s:
        model = get_model(s, model_id)
        assert model is not None
        assert load_weights(s, model) == b"\x00weights\xff" * 100
        s.execute(update(Model).where(Model.id == model_id).values(weights=b"tampered"))
        s.commit()
        model = get_model(s, model_id)
        assert model is not None
        with pytest.raises(WeightsCorrupt, match="refusing"):
            load_weights(s, model)


def test_list_jobs_filters_and_counts(sessions):
    for _ in range(3):
        _running(sessions)
    with sessions() as s:
        jobs.create_job(s, SPEC, "key", 1)
        s.commit()
        rows, total = jobs.list_jobs(s, JobStatus.running, limit=2, offset=0)
        assert total == 3 and len(rows) == 2
        assert jobs.list_jobs(s, JobStatus.queued, 10, 0)[1] == 1
        assert jobs.job_by_idempotency_key(s, "key") is not None
        assert s.execute(text("SELECT count(*) FROM jobs")).scalar() == 4
