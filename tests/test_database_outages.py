"""PostgreSQL out at the worst moments, for real (the server refuses connections and terminates
the ones it has): after an API request's last read, when only the session's closing rollback is
left (issue 24, 8); while a worker registers a trained model (issue 24, 3)."""

from __future__ import annotations

import logging
import threading
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, event, text

from api.main import create_app
from services.registry import jobs
from services.registry.db import make_engine, make_sessionmaker
from services.registry.migrate import upgrade
from services.registry.pending import Pending, read, register_pending, waiting
from services.registry.tables import Job, JobStatus
from services.settings import Settings
from tests.conftest import PG_ADMIN_URL, allow_connections, service_env
from worker.tasks import KEPT, register


def settings_of(tmp_path, database_url: str, queue_name: str, **extra: str) -> Settings:
    env = service_env(tmp_path, database_url, queue_name, **extra)
    values: dict[str, Any] = {k.removeprefix("HANDEYE_").lower(): v for k, v in env.items()}
    return Settings(**values)


@pytest.fixture
def pg_client(pg_url, tmp_path, queue_name):
    app = create_app(settings_of(tmp_path, pg_url, queue_name))
    with TestClient(app) as client:  # server exceptions are raised here: a traceback fails the test
        yield app, client


def test_a_connection_cut_after_the_last_read_is_a_warning_not_a_traceback(pg_client, caplog):
    app, client = pg_client
    admin = create_engine(PG_ADMIN_URL, isolation_level="AUTOCOMMIT")
    armed = {"cut": False}

    @event.listens_for(app.state.engine, "after_cursor_execute")
    def cut_after_the_page_read(connection, _cursor, statement, *_args) -> None:
        # GET /models reads a count, then the page (ORDER BY): cut the connection after the page.
        if armed["cut"] and "FROM models" in statement and "ORDER BY" in statement:
            armed["cut"] = False
            pid = connection.exec_driver_sql("SELECT pg_backend_pid()").scalar()
            with admin.connect() as c:
                c.execute(text("SELECT pg_terminate_backend(:pid)"), {"pid": pid})

    caplog.set_level(logging.WARNING)
    for _ in range(5):
        armed["cut"] = True
        r = client.get("/models")
        assert r.status_code == 200 and r.json()["total"] == 0, r.text
        assert not armed["cut"]  # the cut happened
    admin.dispose()
    assert client.get("/healthz").json()["database"]["ok"]  # the pool left the dead connections
    lost = [r for r in caplog.records if "connection lost after the answer" in r.getMessage()]
    assert len(lost) == 5 and all(r.levelno == logging.WARNING and not r.exc_info for r in lost)
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]


# -- a worker registering a trained model ----------------------------------------------------------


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
    model_id = register(sessions, kept_model(job_id), settings)
    assert model_id not in (None, KEPT)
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
        assert register(sessions, kept_model(job_id), settings) == KEPT
        (path,) = waiting(settings.data_dir)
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
