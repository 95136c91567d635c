"""No secret setting reaches an answer or a log line: the Redis URL's password, the database URL's
password and the API key, on every path that formats a URL or reports a connection failure.

Real processes on real Redis and PostgreSQL (which trusts loopback, so a password in the URL is
sent and ignored): the API with Redis unreachable (503s, /healthz) and then the database
unreachable too; a worker that trains a job through a Redis URL with a password and then lives
through the database outage; workers that cannot start (``python -m worker`` as compose runs
it, ``handeye worker``); ``handeye db upgrade`` and ``worker.health`` failing and succeeding. Every answer's
body and headers and every byte the processes printed are searched for the secrets. Passwords
given as query parameters (``?password=``, which redis-py and libpq both accept) are checked on
an in-process app.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from redis import Redis
from rq import Queue

from services.settings import Settings
from tests.conftest import REDIS_URL, REPO, TINY_JOB, allow_connections, free_port, service_env

pytestmark = pytest.mark.slow

REDIS_PW = f"redispw-{uuid.uuid4().hex}"
DB_PW = f"dbpw-{uuid.uuid4().hex}"
API_KEY = f"apikey-{uuid.uuid4().hex}"
SECRETS = (REDIS_PW, DB_PW, API_KEY)


def assert_no_secret(text: str, where: str) -> None:
    for secret in SECRETS:
        assert secret not in text, f"a secret ({secret[:7]}...) appears in {where}:\n{text[-3000:]}"


def assert_clean(r: httpx.Response, where: str) -> None:
    assert_no_secret(r.text, f"the body of {where}")
    assert_no_secret(repr(list(r.headers.multi_items())), f"the headers of {where}")


def with_password(url: str, password: str) -> str:
    """conftest's PostgreSQL URL (user postgres, no password) with ``password`` added."""
    return url.replace("://postgres@", f"://postgres:{password}@", 1)


def run(argv: list[str], env: dict[str, str], timeout_s: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        argv, cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout_s, check=False
    )


def spawn(argv: list[str], env: dict[str, str], log: Path) -> subprocess.Popen:
    return subprocess.Popen(argv, cwd=REPO, env=env, stdout=log.open("wb"), stderr=subprocess.STDOUT)


@pytest.fixture
def queue_name() -> Iterator[str]:
    name = f"handeye-test-{uuid.uuid4().hex[:12]}"
    yield name
    Queue(name, connection=Redis.from_url(REDIS_URL)).delete(delete_jobs=True)


def test_no_secret_in_any_answer_or_log_line(tmp_path, pg_url, queue_name):
    dead = free_port()  # nothing listens here
    db_url = with_password(pg_url, DB_PW)
    # The shared Redis has no password: it takes one given with AUTH and ignores it, so a worker
    # with this URL really runs (the test's Redis database, so nothing else is disturbed).
    live_redis = REDIS_URL.replace("redis://", f"redis://:{REDIS_PW}@", 1)
    base_env = {
        **os.environ,
        **service_env(tmp_path / "data", db_url, queue_name),
        "HANDEYE_API_KEY": API_KEY,
        "HANDEYE_LOG_LEVEL": "DEBUG",  # the most any process ever logs
        "HANDEYE_CALIBRATION_TARGETS": "3",
        "HANDEYE_CALIBRATION_TOUCHES": "1",
    }
    api_env = {**base_env, "HANDEYE_REDIS_URL": f"redis://:{REDIS_PW}@127.0.0.1:{dead}/0"}
    worker_env = {**base_env, "HANDEYE_REDIS_URL": live_redis}
    no_db_env = {
        **api_env,
        "HANDEYE_DATABASE_URL": f"postgresql+psycopg2://postgres:{DB_PW}@127.0.0.1:{dead}/x",
    }
    logs = tmp_path / "logs"
    logs.mkdir()
    port = free_port()
    base = f"http://127.0.0.1:{port}"

    # Everything that loads torch starts at once: the API, the worker that runs a job, and two
    # workers that cannot start: as compose runs one (Redis unreachable), and the command's way
    # (the database unreachable).
    api = spawn([sys.executable, "-m", "handeye", "serve", "--port", str(port)], api_env, logs / "api.log")
    worker = spawn([sys.executable, "-m", "worker"], worker_env, logs / "worker.log")
    failing = {
        "python -m worker, Redis unreachable": spawn(
            [sys.executable, "-m", "worker"], api_env, logs / "worker-no-redis.log"
        ),
        "handeye worker, database unreachable": spawn(
            [sys.executable, "-m", "handeye", "worker"], no_db_env, logs / "worker-no-db.log"
        ),
    }
    try:
        # The commands, failing and succeeding, while those load.
        commands = {
            "db upgrade": run([sys.executable, "-m", "handeye", "db", "upgrade"], api_env),
            "db upgrade, database unreachable": run(
                [sys.executable, "-m", "handeye", "db", "upgrade"], no_db_env
            ),
            "db upgrade, URL unparsable": run(
                [sys.executable, "-m", "handeye", "db", "upgrade"],
                {**api_env, "HANDEYE_DATABASE_URL": f"postgresql://postgres:{DB_PW}@127.0.0.1:port/x"},
            ),
            "worker.health, Redis unreachable": run([sys.executable, "-m", "worker.health"], api_env),
        }
        assert commands["db upgrade"].returncode == 0, commands["db upgrade"].stderr
        assert "postgres:***@127.0.0.1" in commands["db upgrade"].stdout  # it printed the URL, redacted
        for name, done in commands.items():
            if name != "db upgrade":
                assert done.returncode != 0, (name, done.stdout, done.stderr)
            assert_no_secret(done.stdout + done.stderr, name)

        answers = drive_the_api(base, api, dead)
        job_id = run_a_job(base, worker_env)
        # The database goes away with the worker idle and the API up: both log it, and say so.
        allow_connections(db_url, False)
        try:
            health = httpx.get(f"{base}/healthz", timeout=30)
            listing = httpx.get(f"{base}/jobs/{job_id}", timeout=30)
            time.sleep(2.5)  # a few reaper passes fail in both processes
        finally:
            allow_connections(db_url, True)
        assert health.status_code == 503 and not health.json()["database"]["ok"], health.text
        assert "postgres:***@127.0.0.1" in health.json()["database"]["detail"], health.text
        assert listing.status_code == 503, listing.text
        answers += [
            ("/healthz, database unreachable", health),
            ("GET /jobs/{id}, database unreachable", listing),
        ]
        for where, r in answers:
            assert_clean(r, where)

        for name, proc in failing.items():
            assert proc.wait(timeout=120) != 0, name
    finally:
        # The API stops as it is told (its shutdown lines are read too); workers are killed: an
        # idle RQ worker can take up to 60 s to honour SIGTERM (docs/operations.md), and each log
        # line is written whole as it happens.
        api.send_signal(signal.SIGTERM)
        for proc in (worker, *failing.values()):
            proc.kill()
        for proc in (api, worker, *failing.values()):
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()

    printed = {p.name: p.read_text(errors="replace") for p in sorted(logs.glob("*.log"))}
    assert "api ready" in printed["api.log"] and "database error" in printed["api.log"]
    assert "Application shutdown complete" in printed["api.log"]
    assert "job succeeded" in printed["worker.log"] and "reaper pass failed" in printed["worker.log"]
    assert "Error 111 connecting" in printed["worker-no-redis.log"]
    assert "handeye: worker: (psycopg2.OperationalError)" in printed["worker-no-db.log"]
    for name, text_ in printed.items():
        assert_no_secret(text_, name)


def drive_the_api(base: str, api: subprocess.Popen, dead: int) -> list[tuple[str, httpx.Response]]:
    """Every answer the API gives with Redis unreachable (it starts anyway: the registry answers)."""
    deadline = time.monotonic() + 90
    while True:
        assert api.poll() is None, "the API exited"
        try:
            first = httpx.get(f"{base}/healthz", timeout=5)
            break
        except httpx.TransportError:
            assert time.monotonic() < deadline, "the API never answered"
            time.sleep(0.3)
    assert first.status_code == 503 and not first.json()["redis"]["ok"], first.text
    assert f":***@127.0.0.1:{dead}" in first.json()["redis"]["detail"], first.text  # named, redacted
    refused = httpx.post(f"{base}/jobs", json=TINY_JOB, headers={"X-API-Key": API_KEY})
    assert refused.status_code == 503 and f":***@127.0.0.1:{dead}" in refused.json()["detail"], refused.text
    answers = [
        ("/healthz", first),
        ("POST /jobs, Redis unreachable", refused),
        ("POST /jobs, no key", httpx.post(f"{base}/jobs", json=TINY_JOB)),
        ("POST /jobs, wrong key", httpx.post(f"{base}/jobs", json=TINY_JOB, headers={"X-API-Key": "nope"})),
        ("GET /jobs", httpx.get(f"{base}/jobs")),
        ("GET /models", httpx.get(f"{base}/models")),
        ("GET /openapi.json", httpx.get(f"{base}/openapi.json")),
        ("GET /nowhere", httpx.get(f"{base}/nowhere")),
    ]
    assert [r.status_code for _, r in answers[2:5]] == [401, 401, 200]
    return answers


def run_a_job(base: str, worker_env: dict[str, str]) -> str:
    """A job admitted straight into the registry and onto Redis (the API cannot reach Redis), run by
    the worker whose Redis URL has a password; the API reads the result from the registry."""
    from services.registry.admission import admit
    from services.registry.db import make_engine, make_sessionmaker
    from services.spec import JobSpec
    from worker.queue import RQJobQueue, job_queue, redis_connection

    settings = Settings(
        database_url=worker_env["HANDEYE_DATABASE_URL"],
        redis_url=worker_env["HANDEYE_REDIS_URL"],
        queue_name=worker_env["HANDEYE_QUEUE_NAME"],
    )
    engine = make_engine(settings.database_url)
    try:
        with make_sessionmaker(engine)() as session:
            queue = RQJobQueue(job_queue(settings, redis_connection(settings)), settings)
            job_id = admit(session, queue, JobSpec.model_validate(TINY_JOB), None, 10).job.id
    finally:
        engine.dispose()
    deadline = time.monotonic() + 90
    while (job := httpx.get(f"{base}/jobs/{job_id}").json())["status"] in ("queued", "running"):
        assert time.monotonic() < deadline, job
        time.sleep(0.3)
    assert job["status"] == "succeeded", job
    return job_id


def test_passwords_in_query_parameters_are_redacted_too(tmp_path, pg_url, queue_name, caplog):
    """``redis://host/0?password=...`` and ``postgresql://user@host/db?password=...`` are URLs both
    drivers accept; the API names them in /healthz, its 503s and its start-up line."""
    from fastapi.testclient import TestClient

    from api.main import create_app

    dead = free_port()
    settings = Settings(
        data_dir=tmp_path,
        database_url=f"{pg_url}?password={DB_PW}",
        redis_url=f"redis://127.0.0.1:{dead}/0?password={REDIS_PW}",
        queue_name=queue_name,
        api_key=API_KEY,
        reaper_interval_s=3600,
    )
    caplog.set_level(logging.DEBUG)
    with TestClient(create_app(settings)) as c:
        health = c.get("/healthz")
        refused = c.post("/jobs", json=TINY_JOB, headers={"X-API-Key": API_KEY})
    assert health.status_code == 503 and f"127.0.0.1:{dead}" in health.json()["redis"]["detail"], health.text
    assert refused.status_code == 503 and "password=***" in refused.json()["detail"], refused.text
    assert_clean(health, "/healthz")
    assert_clean(refused, "POST /jobs")
    assert "api ready" in caplog.text
    records = "\n".join(f"{r.getMessage()} {r.__dict__}" for r in caplog.records)
    assert_no_secret(records, "the API's log records")
