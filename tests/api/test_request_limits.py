"""Admission limits of the API, on a real SQLite registry and the real Redis: a body over
HANDEYE_MAX_BODY_BYTES is a 413 naming it (the samples limit binds first on /calibrations), a full
queue a 429, a budget over the service's ceilings a 422 naming the setting; and workers writing
progress as fast as they can never lock the API out of the database."""

from __future__ import annotations

import subprocess
import sys

from fastapi.testclient import TestClient
from sqlalchemy import text

from api.main import create_app
from services.registry import jobs
from services.registry.tables import Job
from tests.api.calibration_cells import BOX_HI_M, BOX_LO_M, Q_HOME_RAD, cell_samples, true_camera
from tests.conftest import REPO, TINY_JOB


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


def test_a_calibration_past_its_work_limit_is_a_503_naming_the_setting(settings):
    """Issue 35, 1: a request's computation is bounded; past HANDEYE_REQUEST_WORK_S it stops."""
    samples = cell_samples(true_camera(), seed=7, n=200)
    box = {"lo": BOX_LO_M.tolist(), "hi": BOX_HI_M.tolist()}
    plan = {
        "samples": samples,
        "box_base_m": box,
        "home_joints_rad": Q_HOME_RAD.tolist(),
        "camera_noise_mm": 0.5,
    }
    with limited(settings, request_work_s=1e-6) as c:
        for r in (
            c.post("/calibrations", json={"samples": samples}),
            c.post("/calibrations/plan", json=plan),
        ):
            assert r.status_code == 503, r.text
            assert "HANDEYE_REQUEST_WORK_S" in r.json()["detail"] and r.headers["Retry-After"], r.text
        assert c.get("/calibrations").json()["total"] == 0  # nothing stored
    with limited(settings) as c:
        assert c.post("/calibrations", json={"samples": samples}).status_code == 201
        assert c.post("/calibrations/plan", json=plan).status_code == 200
