"""Faults a production cell sees, done for real to uvicorn and RQ workers as subprocesses: a
worker SIGKILLed mid-job, a running job cancelled, the API and workers restarted, Redis stopped
and started again. The service runs with an API key throughout, and its logs are read at the end
to check the key never reached them."""

from __future__ import annotations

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
from rq import Worker as RQWorker

from services.task.camera import CameraPose
from tests.conftest import SMALL_JOB, TINY_JOB, RedisServer, Service, service_env, wait_for_status

pytestmark = pytest.mark.slow

KEY = f"key-{uuid.uuid4().hex}"
WRONG_KEY = f"wrong-{uuid.uuid4().hex}"
AUTH = {"X-API-Key": KEY}
# Trains until stopped: a job that is surely still running when the test acts on it.
LONG_JOB = {**SMALL_JOB, "budget": {"max_episodes": 150_000, "max_seconds": 600, "stop_at_success": None}}


def submit(base: str, spec: dict, **headers: str) -> str:
    r = httpx.post(f"{base}/jobs", json=spec, headers={**AUTH, **headers}, timeout=30)
    assert r.status_code == 202, r.text
    return r.json()["id"]


def wait_running(base: str, job_id: str, timeout_s: float = 90) -> dict:
    deadline = time.monotonic() + timeout_s
    while True:
        job = httpx.get(f"{base}/jobs/{job_id}", timeout=10).json()
        if job["status"] == "running" and job["progress"]:
            return job
        assert job["status"] in ("queued", "running"), job
        assert time.monotonic() < deadline, f"job never reported progress: {job}"
        time.sleep(0.3)


def stop(proc: subprocess.Popen) -> None:
    """SIGTERM, then SIGKILL after 30 s, as compose's stop_grace_period does: an idle RQ worker can
    hang in its warm shutdown (docs/operations.md), and callers stop only idle processes."""
    proc.terminate()
    try:
        proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=10)


@pytest.fixture(scope="module")
def redis(tmp_path_factory) -> Iterator[RedisServer]:
    """A Redis of this module's own, so one test can stop it and start it again."""
    server = RedisServer(tmp_path_factory.mktemp("redis"))
    server.start()
    yield server
    server.stop()


@pytest.fixture(scope="module")
def service(tmp_path_factory, redis) -> Iterator[Service]:
    """One API and one worker shared by the tests below, which run in order."""
    log_dir = tmp_path_factory.mktemp("faults")
    env = service_env(log_dir / "data", "", "handeye-test", HANDEYE_API_KEY=KEY, HANDEYE_REDIS_URL=redis.url)
    service = Service(env, log_dir)
    service.start_api()
    service.start_worker()
    yield service
    # SIGKILL: a worker that lived through the Redis outage can hang in RQ's warm shutdown, and
    # how workers stop is not what this module tests.
    for worker in service.workers:
        worker.kill()
    service.stop()


def test_sigkilled_worker_fails_its_job_and_a_new_worker_drains_the_queue(service):
    base = service.base_url
    long_id = submit(base, LONG_JOB)
    wait_running(base, long_id)
    waiting = [submit(base, {**TINY_JOB, "seed": i}) for i in range(2)]

    os.kill(service.workers[-1].pid, signal.SIGKILL)
    job = wait_for_status(base, long_id, {"failed", "succeeded", "cancelled", "queued"}, timeout_s=120)
    assert job["status"] == "failed" and "stopped sending heartbeats" in job["error"], job
    assert all(httpx.get(f"{base}/jobs/{i}").json()["status"] == "queued" for i in waiting)

    service.start_worker()
    for job_id in waiting:
        job = wait_for_status(base, job_id, {"succeeded", "failed", "cancelled"}, timeout_s=120)
        assert job["status"] == "succeeded" and job["attempt"] == 1, job
    assert httpx.get(f"{base}/jobs/{long_id}").json()["status"] == "failed"


def test_cancelled_running_job_stops_and_frees_the_worker(service):
    base = service.base_url
    long_id = submit(base, LONG_JOB)
    wait_running(base, long_id)
    r = httpx.post(f"{base}/jobs/{long_id}/cancel", headers=AUTH)
    assert r.status_code == 200 and r.json()["status"] == "cancelled"
    frozen = r.json()["progress"]

    # One worker: the next job runs only once the cancelled one has let go of it.
    next_id = submit(base, TINY_JOB)
    job = wait_for_status(base, next_id, {"succeeded", "failed", "cancelled"}, timeout_s=60)
    assert job["status"] == "succeeded", job
    cancelled = httpx.get(f"{base}/jobs/{long_id}").json()
    assert cancelled["status"] == "cancelled" and cancelled["model_id"] is None
    assert cancelled["progress"] == frozen  # its worker wrote nothing after the cancel
    worker_log = service.logs(f"worker{len(service.workers) - 1}").splitlines()
    assert any("job stopped" in line and long_id in line for line in worker_log)


def test_restart_of_api_and_workers_loses_no_job_or_model(service):
    base = service.base_url
    running = httpx.get(f"{base}/jobs", params={"status": "running"}).json()
    assert running["total"] == 0, running  # the restart happens at rest
    for worker in service.workers:
        if worker.poll() is None:
            stop(worker)
    queued = [submit(base, {**TINY_JOB, "seed": 10})]
    before_jobs = httpx.get(f"{base}/jobs", params={"limit": 500}).json()
    before_models = httpx.get(f"{base}/models", params={"limit": 500}).json()
    assert before_models["total"] >= 3

    stop(service.api)
    service.start_api()
    service.start_worker()
    for job_id in queued:
        job = wait_for_status(base, job_id, {"succeeded", "failed", "cancelled"}, timeout_s=120)
        assert job["status"] == "succeeded" and job["attempt"] == 1, job

    after = {j["id"]: j for j in httpx.get(f"{base}/jobs", params={"limit": 500}).json()["items"]}
    for job in before_jobs["items"]:
        if job["id"] not in queued:
            assert after[job["id"]] == job  # untouched by the restart
    models = httpx.get(f"{base}/models", params={"limit": 500}).json()
    assert models["total"] == before_models["total"] + len(queued)
    for model in before_models["items"]:
        weights = httpx.get(f"{base}/models/{model['id']}/weights", headers=AUTH)
        assert weights.status_code == 200 and weights.headers["X-Weights-SHA256"] == model["weights_sha256"]


def test_redis_outage_refuses_submissions_and_recovers_by_itself(service, redis):
    base = service.base_url
    model = httpx.get(f"{base}/models").json()["items"][0]
    lo, hi = model["target_box_base_m"]["lo"], model["target_box_base_m"]["hi"]
    camera = CameraPose.from_quaternion(**model["camera_pose_base"])
    target = ",".join(map(str, camera.to_camera([(a + b) / 2 for a, b in zip(lo, hi, strict=True)])))
    jobs_before = httpx.get(f"{base}/jobs").json()["total"]

    redis.stop()
    r = httpx.post(f"{base}/jobs", json=TINY_JOB, headers=AUTH, timeout=30)
    assert r.status_code == 503 and int(r.headers["Retry-After"]) > 0, r.text
    assert "Redis" in r.json()["detail"] and "no job was created" in r.json()["detail"]
    assert httpx.get(f"{base}/jobs").json()["total"] == jobs_before
    assert httpx.get(f"{base}/models").status_code == 200
    answer = httpx.get(f"{base}/predict", params={"model_id": model["id"], "target": target})
    assert answer.status_code == 200, answer.text
    health = httpx.get(f"{base}/healthz")
    assert health.status_code == 503 and health.json()["database"]["ok"] and not health.json()["redis"]["ok"]

    redis.start()  # the same port, and empty: nothing of the service's survived in it
    job_id = submit(base, TINY_JOB)
    job = wait_for_status(base, job_id, {"succeeded", "failed", "cancelled"}, timeout_s=120)
    assert job["status"] == "succeeded", job  # the worker that lived through the outage ran it
    # (Such a worker's warm shutdown can hang in RQ's pubsub thread; docs/operations.md.)


def healthz_workers(base: str) -> int | None:
    """The workers /healthz counts on the queue (None while Redis is down)."""
    detail = httpx.get(f"{base}/healthz", timeout=10).json()["redis"]
    return int(detail["detail"].split(", ")[1].split()[0]) if detail["ok"] else None


def wait_registered(service: Service, timeout_s: float = 30) -> float:
    """Seconds until /healthz and the compose health check (python -m worker.health) both count
    the service's live worker again."""
    t0 = time.monotonic()
    while True:
        health = subprocess.run(
            [sys.executable, "-m", "worker.health"], env=service.env, capture_output=True, text=True
        )
        if healthz_workers(service.base_url) == 1 and health.returncode == 0:
            return time.monotonic() - t0
        assert time.monotonic() - t0 < timeout_s, (health.stdout, health.stderr, service.tail("api"))
        time.sleep(0.2)


def live_worker(service: Service) -> subprocess.Popen:
    (worker,) = [w for w in service.workers if w.poll() is None]
    return worker


def test_a_job_ending_while_redis_is_down_leaves_its_worker_taking_jobs(service, redis):
    """Issue 24, 1: RQ's work loop quit on the Redis error of a job's end (its bookkeeping), and
    the process exited; queued jobs then waited for a worker nobody started."""
    base = service.base_url
    worker = live_worker(service)
    job_id = submit(
        base, {**LONG_JOB, "budget": {"max_episodes": 150_000, "max_seconds": 3, "stop_at_success": None}}
    )
    wait_running(base, job_id)
    redis.stop()
    job = wait_for_status(base, job_id, {"succeeded", "failed", "cancelled"}, timeout_s=120)
    assert job["status"] == "succeeded" and job["model_id"], job  # the registry does not need Redis
    log_name = f"worker{service.workers.index(worker)}"
    deadline = time.monotonic() + 30
    while "taking jobs again once Redis answers" not in service.logs(log_name):
        assert worker.poll() is None, service.tail(log_name)  # on today's main: "quitting", exit
        assert time.monotonic() < deadline, service.tail(log_name)
        time.sleep(0.2)
    time.sleep(2)  # Redis stays down a while longer: the worker waits for it, alive
    assert worker.poll() is None, service.tail(log_name)

    redis.start()  # empty: the worker's registration and the RQ job are gone with the old one
    wait_registered(service)
    next_id = submit(base, TINY_JOB)
    job = wait_for_status(base, next_id, {"succeeded", "failed", "cancelled"}, timeout_s=120)
    assert job["status"] == "succeeded" and job["worker"].endswith(f":{worker.pid}"), job


def restart_empty_with_rq_heartbeat(redis: RedisServer, service: Service) -> None:
    """Stop Redis and start it empty, then send the workers' heartbeats as RQ's own code does
    before the registration check can look (RQ's idle loop sends one as soon as Redis answers): it
    re-creates each worker's hash with only ``last_heartbeat``, in neither of the sets RQ lists
    workers by. Issue 35, 2: a check of the hash alone then found the worker registered and never
    wrote its registration again."""
    prefix = RQWorker.redis_worker_namespace_prefix
    connection = Redis.from_url(redis.url, decode_responses=True)
    names = [str(key).removeprefix(prefix) for key in connection.smembers("rq:workers")]
    assert names, "no worker was registered before the restart"
    redis.stop()
    redis.start()
    queue = service.env["HANDEYE_QUEUE_NAME"]
    for name in names:
        RQWorker([queue], connection=Redis.from_url(redis.url), name=name).heartbeat()


def test_a_worker_is_registered_again_after_redis_restarts_empty(service, redis):
    """Issue 24, 2 and issue 35, 2: a worker that lived through a Redis restart was not registered
    any more, so /healthz counted 0 workers and compose's health check failed while it ran jobs;
    RQ's heartbeat, which re-creates the worker's hash, must not hide that."""
    base = service.base_url
    worker = live_worker(service)
    wait_registered(service)
    restart_empty_with_rq_heartbeat(redis, service)  # idle worker, Redis back empty
    wait_registered(service)

    job_id = submit(base, LONG_JOB)
    wait_running(base, job_id)
    restart_empty_with_rq_heartbeat(redis, service)  # Redis back empty while the worker trains
    wait_registered(service)
    assert httpx.get(f"{base}/jobs/{job_id}").json()["status"] == "running"
    assert httpx.post(f"{base}/jobs/{job_id}/cancel", headers=AUTH).json()["status"] == "cancelled"
    assert worker.poll() is None
    assert "registered again" in service.logs(f"worker{service.workers.index(worker)}")
    worker.terminate()  # and a worker that lived through Redis restarts still stops when asked
    assert worker.wait(timeout=30) == 0, service.tail(f"worker{service.workers.index(worker)}")


def test_the_api_key_is_never_logged(service):
    base = service.base_url
    assert httpx.post(f"{base}/jobs", json=TINY_JOB, headers={"X-API-Key": WRONG_KEY}).status_code == 401
    assert httpx.get(f"{base}/models").status_code == 200
    logs = [p.read_text(errors="replace") for p in Path(service.log_dir).glob("*.log")]
    assert logs and any("api ready" in text for text in logs)
    for text in logs:
        assert KEY not in text and WRONG_KEY not in text
