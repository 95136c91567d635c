"""PostgreSQL out, for real (the server refuses connections and terminates the ones it has), while
a worker registers a trained model (issue 24, 3): a short outage is retried until the model is in, a
longer one keeps the model on disk until the database takes it."""

from __future__ import annotations

import threading

import pytest

from services.registry import jobs
from services.registry.db import make_engine, make_sessionmaker
from services.registry.migrate import upgrade
from services.registry.pending import Pending, read, register_pending, waiting
from services.registry.tables import Job, JobStatus
from tests.conftest import allow_connections, settings_of
from worker.tasks import register


@pytest.fixture
def running_job(pg_url):
    """A registry on PostgreSQL with one job claimed by this worker (attempt 1)."""
    engine = make_engine(pg_url)
    upgrade(engine)
    sessions = make_sessionmaker(engine)
    with sessions() as s:
        job = jobs.create_job(s, {"dimension": 1}, None, 1)
        s.commit()
        assert jobs.claim(s, job.id, "host:1") == 1
        s.commit()
    yield sessions, job.id
    engine.dispose()


def kept_model(job_id: str) -> Pending:
    registration = jobs.Registration(
        algorithm="ppo",
        dimension=1,
        spec={"dimension": 1},
        metrics={"success_rate": 1.0, "validation": None},
        curve={"episodes": [1, 2]},
        geometry={"target_box_base_m": {"lo": [0.1, 0.2, 0.3], "hi": [0.4, 0.5, 0.6]}},
        weights=bytes(range(256)) * 40,
        artifacts={
            "recording.mcap": ("application/octet-stream", b"\x00mcap"),
            "curve.png": ("image/png", b"png"),
        },
        progress={"episodes": 2},
        calibration={"status": "unavailable", "reason": "test"},
    )
    return Pending(job_id, 1, "host:1", registration)


def test_a_short_outage_while_registering_is_retried_until_the_model_is_in(
    running_job, pg_url, tmp_path, queue_name
):
    sessions, job_id = running_job
    settings = settings_of(tmp_path, pg_url, queue_name, HANDEYE_REGISTRATION_RETRY_S="60")
    allow_connections(pg_url, False)
    threading.Timer(2.0, allow_connections, (pg_url, True)).start()
    outcome = register(sessions, kept_model(job_id), settings)
    model_id = outcome.model_id
    assert model_id is not None and outcome.kept is None
    with sessions() as s:
        job = s.get(Job, job_id)
        assert job.status == JobStatus.succeeded and job.model_id == model_id
    assert not waiting(settings.data_dir)


def test_a_longer_outage_keeps_the_model_on_disk_until_the_database_takes_it(
    running_job, pg_url, tmp_path, queue_name
):
    sessions, job_id = running_job
    settings = settings_of(tmp_path, pg_url, queue_name, HANDEYE_REGISTRATION_RETRY_S="1")
    allow_connections(pg_url, False)
    try:
        outcome = register(sessions, kept_model(job_id), settings)
        assert outcome.model_id is None
        (path,) = waiting(settings.data_dir)
        assert outcome.kept == path
        assert read(path) == kept_model(job_id)  # every byte and field, as it was trained
        assert register_pending(sessions, settings.data_dir) == 0  # still out: kept
        assert waiting(settings.data_dir) == [path]
    finally:
        allow_connections(pg_url, True)
    assert register_pending(sessions, settings.data_dir) == 1
    assert not waiting(settings.data_dir)
    with sessions() as s:
        job = s.get(Job, job_id)
        assert job.status == JobStatus.succeeded and job.model is not None
        assert job.model.weights == kept_model(job_id).registration.weights
    (settings.data_dir / "pending" / "foreign.zip").write_bytes(b"not a zip")  # set aside, not fatal
    assert register_pending(sessions, settings.data_dir) == 0
    assert not waiting(settings.data_dir) and (settings.data_dir / "pending" / "foreign.unreadable").exists()
