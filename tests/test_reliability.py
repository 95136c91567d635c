"""Admission limits and the registry database under stress, on real SQLite, PostgreSQL and Redis:
every refusal names its limit and value; concurrent writers neither corrupt the database nor lock
the API out; a database made by the first migration upgrades with its data intact, and the
calibration migration (0002) goes down and up again without losing a row."""

from __future__ import annotations

import hashlib
import subprocess
import sys
import threading
from datetime import datetime

import pytest
from alembic import command
from alembic.script import ScriptDirectory
from fastapi.testclient import TestClient
from sqlalchemy import inspect, text

from api.main import create_app
from services.registry import jobs
from services.registry.db import make_engine, make_sessionmaker
from services.registry.migrate import alembic_config, current_revision, head_revision, upgrade
from services.registry.model_calibration import record_of
from services.registry.tables import Job, JobStatus
from services.registry.trained_models import get_model, load_weights
from tests.conftest import REPO, TINY_JOB


@pytest.fixture(params=["sqlite", "postgresql"])
def database_url(request, tmp_path) -> str:
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'r.sqlite3'}"
    return request.getfixturevalue("pg_url")


def limited(settings, **limits):
    return TestClient(create_app(settings.model_copy(update=limits)))


# -- limits -------------------------------------------------------------------------------------


def test_body_over_the_limit_is_413_naming_it(settings):
    with limited(settings, max_body_bytes=2048) as c:
        big = {**TINY_JOB, "padding": "x" * 4096}
        r = c.post("/jobs", json=big)
        assert r.status_code == 413
        assert "HANDEYE_MAX_BODY_BYTES" in r.json()["detail"] and "2,048" in r.json()["detail"]

        def chunks():  # no Content-Length: counted as it arrives
            for _ in range(8):
                yield b" " * 1024

        r = c.post("/predict", content=chunks(), headers={"content-type": "application/json"})
        assert r.status_code == 413 and "at most 2,048 bytes" in r.json()["detail"]
        assert c.get("/jobs").json()["total"] == 0
        assert c.post("/jobs", json=TINY_JOB).status_code == 202  # under the limit: accepted


def test_the_samples_limit_binds_before_the_body_limit_on_calibrations(settings):
    """Issue 24, 9: 10,001 samples (2.3 MB) met the 1 MiB body limit, not the samples limit the
    docs name. /calibrations takes HANDEYE_CALIBRATION_MAX_SAMPLES x 1,024 bytes; elsewhere the body
    limit holds, and past the calibration ceiling too a 413 names what sets it."""
    assert settings.calibration_max_samples == 10_000 and settings.max_body_bytes == 1 << 20  # defaults
    sample = {
        "tip_cam_m": [-0.118761234567891, -0.121157234567891, 1.73292123456789],
        "joints_rad": [0.1234567891234567] * 6,
    }
    with TestClient(create_app(settings)) as c:
        r = c.post("/calibrations", json={"samples": [sample] * 10_001})
        assert r.status_code == 422, r.text[:300]
        (error,) = r.json()["detail"]
        assert error["field"] == "samples" and "HANDEYE_CALIBRATION_MAX_SAMPLES" in error["msg"], error
        padded = {"samples": [sample], "pad": "x" * (10_000 * 1024)}
        r = c.post("/calibrations", json=padded)
        assert r.status_code == 413 and "HANDEYE_CALIBRATION_MAX_SAMPLES x 1,024 bytes" in r.json()["detail"]
        r = c.post("/jobs", json={**TINY_JOB, "padding": "x" * (2 << 20)})
        assert r.status_code == 413 and "1,048,576 bytes (HANDEYE_MAX_BODY_BYTES)" in r.json()["detail"]


def test_full_queue_is_429_naming_the_limit(settings):
    with limited(settings, max_queued_jobs=2) as c:
        ids = [
            c.post("/jobs", json=TINY_JOB, headers={"Idempotency-Key": f"k{i}"}).json()["id"]
            for i in range(2)
        ]
        r = c.post("/jobs", json={**TINY_JOB, "seed": 9})
        assert r.status_code == 429 and int(r.headers["Retry-After"]) > 0
        assert "HANDEYE_MAX_QUEUED_JOBS=2" in r.json()["detail"]
        # A retried submission of a job already in is still answered with that job.
        again = c.post("/jobs", json=TINY_JOB, headers={"Idempotency-Key": "k0"})
        assert again.status_code == 202 and again.json()["id"] == ids[0]
        c.post(f"/jobs/{ids[0]}/cancel")
        assert c.post("/jobs", json={**TINY_JOB, "seed": 9}).status_code == 202
        assert c.get("/jobs").json()["total"] == 3


def test_budget_ceilings_name_the_setting(settings):
    with limited(settings, max_episodes=100, max_seconds=5.0, max_eval_episodes=10) as c:
        spec = {**TINY_JOB, "budget": {"max_episodes": 101, "max_seconds": 6}, "eval_episodes": 11}
        errors = {e["field"]: e["msg"] for e in c.post("/jobs", json=spec).json()["detail"]}
    assert "100" in errors["budget.max_episodes"] and "HANDEYE_MAX_EPISODES" in errors["budget.max_episodes"]
    assert "HANDEYE_MAX_SECONDS" in errors["budget.max_seconds"]
    assert "HANDEYE_MAX_EVAL_EPISODES" in errors["eval_episodes"]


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


# -- concurrent writers -----------------------------------------------------------------------------


# A worker process reporting progress as fast as it can (real workers do it every 5 s); only the
# registry is imported, so the processes start together and overlap.
_WRITER = """
import sys
from services.registry import jobs
from services.registry.db import make_engine, make_sessionmaker
url, job_id, attempt, beats = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
sessions = make_sessionmaker(make_engine(url, busy_timeout_s=30))
ok = 0
for i in range(beats):
    with sessions() as session:
        ok += jobs.heartbeat(session, job_id, attempt, {"episodes": i, "env_steps": 16 * i})
        session.commit()
print(ok)
"""


def test_concurrent_progress_writers_never_lock_out_the_api(settings):
    beats = 150
    app = create_app(settings.model_copy(update={"heartbeat_timeout_s": 3600.0}))
    with TestClient(app) as c:
        running = []
        with app.state.sessions() as session:
            for _ in range(4):
                job = jobs.create_job(session, TINY_JOB, None, 1)
                session.commit()
                running.append((job.id, jobs.claim(session, job.id, "bench")))
                session.commit()
        writers = [
            subprocess.Popen(
                [sys.executable, "-c", _WRITER, settings.database_url, job_id, str(attempt), str(beats)],
                cwd=REPO,
                stdout=subprocess.PIPE,
                text=True,
            )
            for job_id, attempt in running
        ]
        answers = []
        while any(w.poll() is None for w in writers):
            answers.append(c.get("/jobs", params={"status": "running"}).status_code)
            answers.append(c.post("/jobs", json=TINY_JOB).status_code)
        assert [int(w.communicate()[0]) for w in writers] == [beats] * 4
        assert set(answers) == {200, 202}
        with app.state.sessions() as session:
            assert session.execute(text("PRAGMA integrity_check")).scalar() == "ok"
            for job_id, _ in running:
                job = session.get(Job, job_id)
                assert job is not None and job.progress["episodes"] == beats - 1


# -- migrations -------------------------------------------------------------------------------------


def _first_revision() -> str:
    base = ScriptDirectory.from_config(alembic_config()).get_base()
    assert base is not None
    return base


def test_a_database_made_by_the_first_migration_upgrades_with_its_data(database_url):
    engine = make_engine(database_url)
    upgrade(engine, _first_revision())
    weights = b"\x00first-revision weights\xff" * 50
    created = datetime(2025, 1, 2, 3, 4, 5)
    # Rows written the way the first revision's code wrote them: plain SQL against its schema.
    job = {"id": "a" * 32, "spec": '{"dimension": 1}', "progress": '{"episodes": 64}', "t": created}
    model = {
        "id": "b" * 32,
        "job": "a" * 32,
        "metrics": '{"success_rate": 1.0}',
        "w": weights,
        "sha": hashlib.sha256(weights).hexdigest(),
        "n": len(weights),
        "t": created,
    }
    with engine.begin() as c:
        c.execute(
            text(
                "INSERT INTO jobs (id, status, spec, spec_sha256, idempotency_key, progress, error, attempt,"
                " max_attempts, worker, created_at, started_at, finished_at, heartbeat_at) VALUES (:id,"
                " 'succeeded', :spec, 'abc', 'key-1', :progress, NULL, 1, 1, 'h:1', :t, :t, :t, :t)"
            ),
            job,
        )
        c.execute(
            text(
                "INSERT INTO models (id, job_id, algorithm, dimension, spec, metrics, curve, geometry,"
                " weights_sha256, weights_size_bytes, weights, created_at) VALUES"
                " (:id, :job, 'ppo', 1, '{}', :metrics, '{}', '{}', :sha, :n, :w, :t)"
            ),
            model,
        )
        c.execute(
            text(
                "INSERT INTO artifacts (job_id, name, media_type, sha256, size_bytes, data, created_at)"
                " VALUES (:job, 'recording.mcap', 'application/octet-stream', 'x', 4, :d, :t)"
            ),
            {"job": "a" * 32, "d": b"mcap", "t": created},
        )
        c.execute(
            text(
                "INSERT INTO jobs (id, status, spec, spec_sha256, attempt, max_attempts, created_at)"
                " VALUES (:id, 'queued', '{}', 'def', 0, 2, :t)"
            ),
            {"id": "c" * 32, "t": created},
        )

    upgrade(engine)
    assert current_revision(engine) == head_revision()
    with make_sessionmaker(engine)() as session:
        done, waiting = session.get(Job, "a" * 32), session.get(Job, "c" * 32)
        assert done is not None and waiting is not None
        assert done.status == JobStatus.succeeded and done.progress == {"episodes": 64}
        assert done.idempotency_key == "key-1" and done.created_at.replace(tzinfo=None) == created
        assert done.model_id == "b" * 32 and waiting.status == JobStatus.queued and waiting.max_attempts == 2
        stored = get_model(session, "b" * 32)
        assert stored is not None
        assert load_weights(session, stored) == weights and stored.metrics == {"success_rate": 1.0}
        # 0002's column: the old model has no calibration, and says why.
        assert stored.calibration is None
        assert record_of(stored)["status"] == "unavailable" and "0002" in record_of(stored)["reason"]
        assert jobs.claim(session, "c" * 32, "h:2") == 1  # the old queued job still runs
    engine.dispose()


def test_calibration_migration_downgrades_and_upgrades_with_the_data(database_url):
    engine = make_engine(database_url)
    upgrade(engine)
    sessions = make_sessionmaker(engine)
    calibration = {
        "status": "ok",
        "T_base_cam": [[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]],
    }
    with sessions() as session:
        job = jobs.create_job(session, TINY_JOB, "key-2", 1)
        session.commit()
        attempt = jobs.claim(session, job.id, "h:1")
        assert attempt is not None
        model_id = jobs.succeed(
            session,
            job.id,
            attempt,
            jobs.Registration(
                algorithm="ppo",
                dimension=2,
                spec=TINY_JOB,
                metrics={"success_rate": 0.5},
                curve={},
                geometry={},
                weights=b"w" * 64,
                artifacts={"curve.png": ("image/png", b"png")},
                progress={},
                calibration=calibration,
            ),
        )
        session.commit()
        assert model_id is not None
        model = get_model(session, model_id)
        assert model is not None and model.calibration == calibration

    with engine.connect() as connection:  # on SQLite a table copy, with the foreign keys on
        command.downgrade(alembic_config(connection), _first_revision())
        connection.commit()
    assert current_revision(engine) == _first_revision()
    assert "calibration" not in {c["name"] for c in inspect(engine).get_columns("models")}
    assert {u["name"] for u in inspect(engine).get_unique_constraints("models")} == {"uq_models_job_id"}
    assert [fk["referred_table"] for fk in inspect(engine).get_foreign_keys("models")] == ["jobs"]
    with engine.connect() as c:
        row = c.execute(
            text("SELECT job_id, weights, metrics FROM models WHERE id = :id"), {"id": model_id}
        ).one()
    assert row.job_id == job.id and bytes(row.weights) == b"w" * 64

    upgrade(engine)
    with sessions() as session:
        model = get_model(session, model_id)
        assert model is not None
        assert model.calibration is None and load_weights(session, model) == b"w" * 64
        job_after = session.get(Job, job.id)
        assert job_after is not None and job_after.model_id == model_id
    engine.dispose()
