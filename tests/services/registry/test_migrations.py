"""The registry's migrations with data in the tables, on real SQLite and PostgreSQL: a database made
by the first migration upgrades with its data intact, the calibration migration (0002) goes down
and up again without losing a row, and a database at 0002 upgrades with its models, to which the
client calibrations of 0003 then link (their schema with no data:
tests/services/registry/test_registry.py)."""

from __future__ import annotations

import hashlib
from datetime import datetime

import numpy as np
import pytest
from alembic import command
from alembic.script import ScriptDirectory
from sqlalchemy import inspect, text
from sqlalchemy.exc import IntegrityError

from services.registry import jobs
from services.registry.client_calibrations import create_calibration, get_calibration
from services.registry.db import make_engine, make_sessionmaker
from services.registry.migrate import alembic_config, current_revision, head_revision, upgrade
from services.registry.model_calibration import record_of
from services.registry.tables import Job, JobStatus
from services.registry.trained_models import get_model, load_weights
from tests.conftest import TINY_JOB


@pytest.fixture(params=["sqlite", "postgresql"])
def database_url(request, tmp_path) -> str:
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'r.sqlite3'}"
    return request.getfixturevalue("pg_url")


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


def test_a_database_at_0002_upgrades_with_its_models_and_calibrations_link_to_them(database_url):
    engine = make_engine(database_url)
    upgrade(engine, "0002")
    created = datetime(2025, 2, 3, 4, 5, 6)
    weights = b"\x01weights of revision 0002\xfe" * 40
    with engine.begin() as c:  # rows as revision 0002's code wrote them: plain SQL on its schema
        c.execute(
            text(
                "INSERT INTO jobs (id, status, spec, spec_sha256, attempt, max_attempts, created_at)"
                " VALUES (:id, 'succeeded', '{\"dimension\": 3}', 'abc', 1, 1, :t)"
            ),
            {"id": "a" * 32, "t": created},
        )
        c.execute(
            text(
                "INSERT INTO models (id, job_id, algorithm, dimension, spec, metrics, curve, geometry,"
                " calibration, weights_sha256, weights_size_bytes, weights, created_at)"
                " VALUES (:id, :job, 'ppo', 3, '{}',"
                ' \'{"success_rate": 1.0}\', \'{}\', \'{}\', \'{"status": "unavailable", "reason": "r"}\','
                " :sha, :n, :w, :t)"
            ),
            {
                "id": "b" * 32,
                "job": "a" * 32,
                "sha": hashlib.sha256(weights).hexdigest(),
                "n": len(weights),
                "w": weights,
                "t": created,
            },
        )
    assert "calibrations" not in inspect(engine).get_table_names()

    upgrade(engine)
    assert current_revision(engine) == head_revision() == "0006"
    sessions = make_sessionmaker(engine)
    fit = {
        "T_base_cam": np.eye(4).tolist(),
        "position_m": [0.0, 0.0, 0.0],
        "quaternion_wxyz": [1.0, 0, 0, 0],
        "residual_rms_mm": 0.5,
        "residual_max_mm": 0.9,
        "residuals_mm": [0.5, 0.4, 0.6],
        "n_samples": 3,
        "n_inliers": 3,
        "inlier_mask": [True, True, True],
        "rotation_sigma_deg": None,
        "translation_sigma_mm": None,
        "sigma_method": "bootstrap",
        "bootstrap_resamples": None,
    }
    samples = [{"tip_cam_m": [0.1, 0.2, 1.5], "joints_rad": [0.0, -1.0, 1.5, -2.0, -1.57, 0.0]}] * 3
    with sessions() as session:
        model = get_model(session, "b" * 32)  # the old model survives, weights and all
        assert model is not None
        assert load_weights(session, model) == weights and model.metrics == {"success_rate": 1.0}
        assert model.created_at.replace(tzinfo=None) == created and model.job.status == "succeeded"
        calibration_id = create_calibration(session, fit, samples, [0.0, 0.0, 0.15], model.id).id
        session.commit()
    with sessions() as session:
        stored = get_calibration(session, calibration_id, with_samples=True)
        assert stored is not None
        assert (
            stored.model_id == "b" * 32
            and stored.samples == samples
            and stored.T_base_cam == np.eye(4).tolist()
        )
        assert stored.created_at.tzinfo is not None
    with sessions() as session:  # the link is a foreign key: no calibration of a model that is not there
        with pytest.raises(IntegrityError):
            create_calibration(session, fit, samples, [0.0, 0.0, 0.15], "c" * 32)

    with engine.connect() as connection:  # and back: the table goes, the model stays
        command.downgrade(alembic_config(connection), "0002")
        connection.commit()
    assert current_revision(engine) == "0002" and "calibrations" not in inspect(engine).get_table_names()
    with engine.connect() as c:
        assert c.execute(text("SELECT weights_size_bytes FROM models")).scalar_one() == len(weights)
    engine.dispose()
