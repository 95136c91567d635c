"""The promises of docs/operations.md that no other test kept, each done for real to uvicorn and RQ
workers as subprocesses on real Redis and PostgreSQL (nothing mocked):

* a job with ``retries: 1`` whose worker dies twice fails with the reason (the first death is
  retried; ``tests/e2e/test_job_lifecycle.py`` covers that one alone);
* a worker sent SIGTERM mid-job finishes the job and takes no other; a second SIGTERM stops the
  job at once, and it fails saying so;
* a full queue is a ``429``, and a resubmission with the same ``Idempotency-Key`` is still its job;
* a database outage mid-job: requests are ``503`` with ``Retry-After`` and the driver's error class,
  the worker trains through it and the job succeeds with nothing lost;
* many processes migrating one fresh database at once (SQLite file lock, PostgreSQL advisory lock).

One API on a PostgreSQL database of this module's own serves the first four tests, with four
workers started with it (they load torch together while the first test waits). The tests run in
order and use the workers up: each begins by keeping only as many alive as it needs (``live``),
so each also runs alone, starting what it lacks.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from redis import Redis
from rq import Queue
from sqlalchemy import create_engine, inspect, text

from services.registry.db import make_engine
from services.registry.migrate import current_revision, head_revision
from services.registry.tables import Base
from tests.conftest import (
    PG_ADMIN_URL,
    REDIS_URL,
    REPO,
    TINY_JOB,
    Service,
    allow_connections,
    service_env,
    wait_for_status,
)

pytestmark = pytest.mark.slow

KEY = f"key-{uuid.uuid4().hex}"
AUTH = {"X-API-Key": KEY}
FINAL = {"succeeded", "failed", "cancelled"}
MAX_QUEUED = 3


def timed_job(seconds: float, **extra: object) -> dict:
    """A tiny-network job that trains for ``seconds`` of wall time (the budget is a hard limit
    inside a rollout), then evaluates, records and registers as any job does."""
    budget = {"max_episodes": 150_000, "max_seconds": seconds, "stop_at_success": None}
    return {**TINY_JOB, "budget": budget, **extra}


LONG_JOB = timed_job(600)  # trains until stopped


def submit(base: str, spec: dict, **headers: str) -> str:
    r = httpx.post(f"{base}/jobs", json=spec, headers={**AUTH, **headers}, timeout=30)
    assert r.status_code == 202, r.text
    return r.json()["id"]


def get_job(base: str, job_id: str) -> dict:
    return httpx.get(f"{base}/jobs/{job_id}", timeout=10).json()


def wait_running(base: str, job_id: str, attempt: int = 1, timeout_s: float = 60) -> dict:
    """The job running its ``attempt``, with progress written (so training has begun)."""
    deadline = time.monotonic() + timeout_s
    while True:
        job = get_job(base, job_id)
        if job["status"] == "running" and job["attempt"] == attempt and job["progress"]:
            return job
        assert job["status"] in ("queued", "running"), job
        assert time.monotonic() < deadline, f"attempt {attempt} never reported progress: {job}"
        time.sleep(0.2)


def worker_of(job: dict, workers: list[subprocess.Popen]) -> subprocess.Popen:
    """The worker process running the job (its ``worker`` is host:pid)."""
    pid = int(job["worker"].rsplit(":", 1)[1])
    (worker,) = [w for w in workers if w.pid == pid]
    return worker


def all_logs(service: Service) -> str:
    """Every line the API and the workers wrote so far."""
    return "".join(p.read_text(errors="replace") for p in sorted(Path(service.log_dir).glob("*.log")))


def wait_started(service: Service, job_id: str) -> None:
    """Until a worker has claimed and read the job (its "job started" log line): training begins."""
    started = f'"job started", "job_id": "{job_id}"'
    deadline = time.monotonic() + 60
    while started not in all_logs(service):
        assert time.monotonic() < deadline, get_job(service.base_url, job_id)
        time.sleep(0.05)


def kill_all(workers: list[subprocess.Popen]) -> None:
    for worker in workers:
        if worker.poll() is None:
            worker.kill()
            worker.wait(timeout=10)


def listening(service: Service, workers: list[subprocess.Popen]) -> list[subprocess.Popen]:
    """The workers, once each has loaded and listens on the queue (so none is still competing for
    the CPU with the job a test times)."""
    deadline = time.monotonic() + 90
    for worker in workers:
        log = Path(service.log_dir) / f"worker{service.workers.index(worker)}.log"
        while "Listening on" not in log.read_text(errors="replace"):
            assert worker.poll() is None and time.monotonic() < deadline, log.read_text()[-3000:]
            time.sleep(0.2)
    return workers


def live(service: Service, n: int) -> list[subprocess.Popen]:
    """Exactly ``n`` live workers (some perhaps still starting): extras are killed (they are idle
    between tests), missing ones started."""
    alive = [w for w in service.workers if w.poll() is None]
    kill_all(alive[n:])
    return alive[:n] + [service.start_worker() for _ in range(n - len(alive))]


@pytest.fixture(scope="module")
def pg_database() -> Iterator[str]:
    """A PostgreSQL database of this module's own, which one test makes unreachable for a while."""
    name = f"handeye_test_{uuid.uuid4().hex[:10]}"
    admin = create_engine(PG_ADMIN_URL, isolation_level="AUTOCOMMIT")
    with admin.connect() as c:
        c.execute(text(f'CREATE DATABASE "{name}"'))
    yield name
    with admin.connect() as c:
        c.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
    admin.dispose()


@pytest.fixture(scope="module")
def service(tmp_path_factory, pg_database) -> Iterator[Service]:
    log_dir = tmp_path_factory.mktemp("promises")
    queue_name = f"handeye-test-{uuid.uuid4().hex[:12]}"
    env = service_env(
        log_dir / "data",
        PG_ADMIN_URL.rsplit("/", 1)[0] + f"/{pg_database}",
        queue_name,
        HANDEYE_API_KEY=KEY,
        HANDEYE_MAX_QUEUED_JOBS=str(MAX_QUEUED),
        HANDEYE_RETRY_AFTER_S="7",
        # The calibration after training is not what these tests are about: its minimum.
        HANDEYE_CALIBRATION_TARGETS="3",
        HANDEYE_CALIBRATION_TOUCHES="1",
        HANDEYE_REGISTRATION_RETRY_S="4",
    )
    service = Service(env, log_dir)
    service.start_api()
    for _ in range(4):
        service.start_worker()
    yield service
    kill_all(service.workers)
    service.stop()
    Queue(queue_name, connection=Redis.from_url(REDIS_URL)).delete(delete_jobs=True)


# -- database outage -------------------------------------------------------------------------------


OUTAGE_S = 2.0


def test_database_outage_mid_job_is_503_and_the_job_trains_through(service, pg_database):
    """docs/operations.md, "Database unreachable": requests that need the database answer 503 with
    Retry-After and the driver's error class, never a stack trace; the worker keeps training (its
    heartbeat fails and is retried at the next beat). An outage shorter than
    HANDEYE_HEARTBEAT_TIMEOUT_S (6 s here; the outage is 2 s) costs the job nothing."""
    base = service.base_url
    workers = listening(service, live(service, 4))  # the job runs on one; the others idle meanwhile
    job_id = submit(base, timed_job(7))
    # The outage begins as soon as the worker has claimed and read the job ("job started") and
    # starts training, so it falls inside the budget however slowly this machine runs (the budget
    # is wall time from the start of training).
    wait_started(service, job_id)
    jobs_before = httpx.get(f"{base}/jobs", params={"limit": 500}).json()

    allow_connections(pg_database, False)
    down_at = time.monotonic()
    try:
        answers = [
            httpx.get(f"{base}/jobs/{job_id}", timeout=30),
            httpx.get(f"{base}/models", timeout=30),
            httpx.post(f"{base}/jobs", json=TINY_JOB, headers=AUTH, timeout=30),
        ]
        health = httpx.get(f"{base}/healthz", timeout=30)
        time.sleep(max(0.0, OUTAGE_S - (time.monotonic() - down_at)))
    finally:
        allow_connections(pg_database, True)
    for r in answers:
        assert r.status_code == 503 and r.headers["Retry-After"] == "7", r.text
        detail = r.json()["detail"]
        assert "registry database did not answer (OperationalError)" in detail, detail
        assert "Traceback" not in r.text and "File " not in r.text
    assert health.status_code == 503 and not health.json()["database"]["ok"], health.text

    job = wait_for_status(base, job_id, FINAL, timeout_s=60)
    assert job["status"] == "succeeded" and job["attempt"] == 1 and job["model_id"], job
    assert job["progress"]["episodes"] > 0 and job["progress"]["elapsed_s"] >= 6.5, job  # its whole budget
    model = httpx.get(f"{base}/models/{job['model_id']}").json()
    weights = httpx.get(f"{base}/models/{job['model_id']}/weights", headers=AUTH)
    assert weights.status_code == 200 and weights.headers["X-Weights-SHA256"] == model["weights_sha256"]
    recording = httpx.get(f"{base}/jobs/{job_id}/recording.mcap", headers=AUTH)
    assert recording.status_code == 200 and recording.content

    # Nothing lost, nothing made by the refused submission: the other jobs are as they were.
    after = {j["id"]: j for j in httpx.get(f"{base}/jobs", params={"limit": 500}).json()["items"]}
    assert set(after) == {j["id"] for j in jobs_before["items"]}
    for j in jobs_before["items"]:
        if j["id"] != job_id:
            assert after[j["id"]] == j
    worker_log = service.logs(f"worker{service.workers.index(worker_of(job, workers))}")
    assert "heartbeat failed" in worker_log, worker_log[-6000:]
    assert all(w.poll() is None for w in workers)  # no process gave up


LONG_OUTAGE_S = 12.0  # past the heartbeat timeout (6 s) and the registration retry (4 s) both


def test_database_outage_as_a_job_ends_keeps_its_model(service, pg_database):
    """Issue 24, 3: the database out while a finished job registers its model. The worker retries
    (HANDEYE_REGISTRATION_RETRY_S, 4 s here), then keeps the model on its disk; the job's heartbeat
    is silent past the timeout, so a reaper may take the job for a dead worker's once the database
    is back; the kept model is registered all the same, and the job ends succeeded at attempt 1.
    On the old code the model was thrown away and the reaper failed the job ("died")."""
    base = service.base_url
    (worker,) = listening(service, live(service, 1))
    job_id = submit(base, timed_job(3))
    wait_started(service, job_id)
    time.sleep(1.0)  # the cut comes mid-training; the job ends inside it (3 s of 12)
    allow_connections(pg_database, False)
    try:
        time.sleep(LONG_OUTAGE_S)
    finally:
        allow_connections(pg_database, True)

    deadline = time.monotonic() + 60
    while (job := get_job(base, job_id))["status"] != "succeeded":  # a reaper may fail it first
        assert job["status"] != "cancelled" and time.monotonic() < deadline, (job, all_logs(service)[-4000:])
        time.sleep(0.3)
    assert job["attempt"] == 1 and job["model_id"] and job["error"] is None, job
    model = httpx.get(f"{base}/models/{job['model_id']}").json()
    weights = httpx.get(f"{base}/models/{job['model_id']}/weights", headers=AUTH)
    assert weights.status_code == 200 and weights.headers["X-Weights-SHA256"] == model["weights_sha256"]
    assert httpx.get(f"{base}/jobs/{job_id}/recording.mcap", headers=AUTH).status_code == 200
    log = service.logs(f"worker{service.workers.index(worker)}")
    assert "registering the model failed" in log and "kept model registered" in log, log[-6000:]
    assert not list((Path(service.log_dir) / "data" / "pending").glob("*.zip"))  # nothing left behind
    assert worker.poll() is None
    time.sleep(2.5)  # several reaper passes: a succeeded job stays succeeded
    assert get_job(base, job_id)["status"] == "succeeded"


# -- worker deaths and shutdowns -------------------------------------------------------------------


def test_second_worker_death_fails_a_retried_job_with_the_reason(service):
    """docs/operations.md, "Attempts": with ``retries: 1`` a job whose worker dies is queued again
    once, and fails with the reason if the second attempt's worker dies too."""
    base = service.base_url
    workers = live(service, 4)  # two die here; two are left for the next test
    job_id = submit(base, {**LONG_JOB, "retries": 1})
    try:
        first = worker_of(wait_running(base, job_id, attempt=1), workers)
        os.kill(first.pid, signal.SIGKILL)

        # The reaper queues it again and another worker takes it at once (so fast that a poll
        # rarely sees it queued, and the claim clears the error): the logs say it was requeued.
        second = worker_of(wait_running(base, job_id, attempt=2), workers)
        assert second is not first
        assert "worker died; job queued again" in all_logs(service)
        os.kill(second.pid, signal.SIGKILL)

        job = wait_for_status(base, job_id, FINAL, timeout_s=30)
        assert job["status"] == "failed" and job["attempt"] == 2 and job["model_id"] is None, job
        assert "stopped sending heartbeats" in job["error"] and "attempt 2 of 2" in job["error"], job
        assert "Resubmit the job" in job["error"], job
        time.sleep(2.5)  # several reaper passes: a failed job stays failed
        assert get_job(base, job_id)["status"] == "failed"
    finally:  # if a check failed with the job still running, free its worker
        httpx.post(f"{base}/jobs/{job_id}/cancel", headers=AUTH)


def test_sigterm_lets_the_running_job_finish_and_a_second_sigterm_stops_it(service):
    """docs/operations.md: a worker stopped with SIGTERM mid-job finishes that job first (RQ's warm
    shutdown) and takes no other; a second SIGTERM ends it at once, and its job fails saying the
    worker was shut down. The warm one then exits within seconds (RQ's command listener, which
    SIGTERM joins, once slept 60 s between wake-ups: worker/rq_worker.py wakes it every second)."""
    base = service.base_url
    workers = live(service, 2)
    try:
        finishing = submit(base, timed_job(5))
        stopped = submit(base, LONG_JOB)
        warm = worker_of(wait_running(base, finishing), workers)
        warm.send_signal(signal.SIGTERM)
        cold = worker_of(wait_running(base, stopped), workers)
        assert cold is not warm
        waiting = submit(base, {**TINY_JOB, "seed": 7})  # neither stopping worker may take it

        cold.send_signal(signal.SIGTERM)
        time.sleep(1.5)  # RQ ignores a second signal within 1 s of the first
        assert get_job(base, stopped)["status"] == "running"  # the first SIGTERM stopped nothing
        cold.send_signal(signal.SIGTERM)
        job = wait_for_status(base, stopped, FINAL, timeout_s=15)
        assert job["status"] == "failed" and job["model_id"] is None, job
        assert "shut down mid-job" in job["error"] and "resubmit" in job["error"], job

        job = wait_for_status(base, finishing, FINAL, timeout_s=60)
        assert job["status"] == "succeeded" and job["model_id"], job
        assert job["progress"]["elapsed_s"] >= 4.5, job  # it trained its whole budget
        log = Path(service.log_dir) / f"worker{service.workers.index(warm)}.log"
        deadline = time.monotonic() + 15
        while "stopping on request" not in log.read_text():  # RQ left its loop, taking no job
            assert time.monotonic() < deadline, log.read_text()[-3000:]
            time.sleep(0.2)
        lines = log.read_text().splitlines()
        events = (("warm shut down requested",), ("job succeeded", finishing), ("stopping on request",))
        order = [next(i for i, line in enumerate(lines) if all(w in line for w in words)) for words in events]
        assert order == sorted(order), lines[-20:]
        assert get_job(base, waiting)["status"] == "queued"  # neither took it
        assert httpx.post(f"{base}/jobs/{waiting}/cancel", headers=AUTH).status_code == 200
        assert warm.wait(timeout=30) == 0  # exited on its own, not at the 60 s listener wake-up
    finally:
        kill_all(workers)


# -- admission ---------------------------------------------------------------------------------------


def test_full_queue_is_429_yet_a_resubmission_is_still_its_job(service):
    """No worker runs, so the queue fills; a client retrying a submission that did get in (its
    answer lost, say) gets that job back, not a 429; the same key with another body is a 422."""
    base = service.base_url
    live(service, 0)
    assert httpx.get(f"{base}/jobs", params={"status": "queued"}).json()["total"] == 0
    total = httpx.get(f"{base}/jobs").json()["total"]
    ids = [submit(base, {**TINY_JOB, "seed": i}, **{"Idempotency-Key": f"k{i}"}) for i in range(MAX_QUEUED)]

    for headers in ({"Idempotency-Key": "k-new"}, {}):
        r = httpx.post(f"{base}/jobs", json={**TINY_JOB, "seed": 99}, headers={**AUTH, **headers})
        assert r.status_code == 429, r.text
        assert r.headers["Retry-After"] == "7"
        assert f"HANDEYE_MAX_QUEUED_JOBS={MAX_QUEUED}" in r.json()["detail"]

    # The same key and body, four clients at once: each gets the job it made, none a 429.
    k1 = {**AUTH, "Idempotency-Key": "k1"}
    answers: list[httpx.Response] = []

    def resubmit() -> None:
        answers.append(httpx.post(f"{base}/jobs", json={**TINY_JOB, "seed": 1}, headers=k1))

    threads = [threading.Thread(target=resubmit) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert [(r.status_code, r.json()["id"]) for r in answers] == [(202, ids[1])] * 4
    assert answers[0].headers["Location"] == f"/jobs/{ids[1]}"

    other = httpx.post(f"{base}/jobs", json={**TINY_JOB, "seed": 5}, headers=k1)
    assert other.status_code == 422 and ids[1] in other.json()["message"], other.text
    assert httpx.get(f"{base}/jobs").json()["total"] == total + MAX_QUEUED

    for job_id in ids:  # the next tests start with an empty queue
        assert httpx.post(f"{base}/jobs/{job_id}/cancel", headers=AUTH).json()["status"] == "cancelled"


# -- migrations ------------------------------------------------------------------------------------

# One `handeye db upgrade` each: the processes import, say so, and start together when told.
_MIGRATE = """
import sys, time
from pathlib import Path
from handeye.cli import main
ready, go = Path(sys.argv[1]), Path(sys.argv[2])
ready.touch()
while not go.exists():
    time.sleep(0.01)
sys.exit(main(["db", "upgrade"]))
"""


@pytest.fixture(params=["sqlite", "postgresql"])
def fresh_database_url(request, tmp_path) -> str:
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'fresh' / 'registry.sqlite3'}"
    return request.getfixturevalue("pg_url")


def test_many_processes_migrating_one_fresh_database_at_once(fresh_database_url, tmp_path):
    """docs/operations.md: the schema is migrated at start-up under a lock, so many processes
    starting at once are safe (``docker compose up --scale worker=4`` starts five)."""
    env = {**os.environ, "HANDEYE_DATABASE_URL": fresh_database_url, "HANDEYE_DATA_DIR": str(tmp_path)}
    go = tmp_path / "go"
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", _MIGRATE, str(tmp_path / f"ready{i}"), str(go)],
            cwd=REPO,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for i in range(4)
    ]
    deadline = time.monotonic() + 60
    while not all((tmp_path / f"ready{i}").exists() for i in range(4)):
        assert time.monotonic() < deadline and all(p.poll() is None for p in procs), "a process died"
        time.sleep(0.05)
    go.touch()
    outputs = [p.communicate(timeout=60)[0] for p in procs]
    head = head_revision()
    for proc, out in zip(procs, outputs, strict=True):
        assert proc.returncode == 0, out
        assert f"at revision {head}" in out, out

    engine = make_engine(fresh_database_url)
    try:
        assert current_revision(engine) == head
        with engine.connect() as c:
            assert c.execute(text("SELECT version_num FROM alembic_version")).scalars().all() == [head]
        assert set(inspect(engine).get_table_names()) == {*Base.metadata.tables, "alembic_version"}
    finally:
        engine.dispose()
