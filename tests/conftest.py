"""Shared fixtures for the service tests: real Redis, real SQLite and PostgreSQL, no mocks.

Each test gets its own data directory, its own RQ queue name on Redis database
``HANDEYE_TEST_REDIS_DB`` (default 13) and, for PostgreSQL, its own database
``handeye_test_<random>`` created and dropped around it, so nothing collides with a running
service or another test run.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from redis import Redis
from rq import Queue
from sqlalchemy import create_engine, text

from services.settings import Settings
from tests.jobs import SMALL_JOB, TINY_JOB  # noqa: F401  (the tests import them from here)

# The rendered camera's tests render offscreen on the CPU (Mesa's EGL): set before MuJoCo loads.
os.environ.setdefault("MUJOCO_GL", "egl")

REPO = Path(__file__).resolve().parents[1]
REDIS_URL = f"redis://127.0.0.1:6379/{os.environ.get('HANDEYE_TEST_REDIS_DB', '13')}"
PG_ADMIN_URL = os.environ.get("HANDEYE_TEST_PG_URL", "postgresql+psycopg2://postgres@127.0.0.1:5432/postgres")


@pytest.fixture
def queue_name() -> Iterator[str]:
    name = f"handeye-test-{uuid.uuid4().hex[:12]}"
    yield name
    Queue(name, connection=Redis.from_url(REDIS_URL)).delete(delete_jobs=True)


def service_env(data_dir: Path, database_url: str, queue_name: str, **extra: str) -> dict[str, str]:
    """HANDEYE_* variables for a test's own service; short heartbeats so dead workers show fast."""
    return {
        "HANDEYE_DATA_DIR": str(data_dir),
        "HANDEYE_DATABASE_URL": database_url,
        "HANDEYE_REDIS_URL": REDIS_URL,
        "HANDEYE_QUEUE_NAME": queue_name,
        "HANDEYE_HEARTBEAT_S": "1",
        "HANDEYE_HEARTBEAT_TIMEOUT_S": "6",
        "HANDEYE_REAPER_INTERVAL_S": "1",
        "HANDEYE_MAX_EPISODES": "200000",
        "HANDEYE_MAX_SECONDS": "3600",
        **extra,
    }


@pytest.fixture
def settings(tmp_path: Path, queue_name: str) -> Settings:
    env = service_env(tmp_path, "", queue_name)
    values: dict[str, Any] = {k.removeprefix("HANDEYE_").lower(): v for k, v in env.items()}
    return Settings(**values)


def settings_of(tmp_path, database_url: str, queue_name: str, **extra: str) -> Settings:
    """The ``settings`` fixture's, on another database and with extra HANDEYE_* variables (the
    outage tests: a service of their own on PostgreSQL)."""
    env = service_env(tmp_path, database_url, queue_name, **extra)
    values: dict[str, Any] = {k.removeprefix("HANDEYE_").lower(): v for k, v in env.items()}
    return Settings(**values)


def exact_arm(settings: Settings) -> Settings:
    """``settings`` with no allowance for an arm off its nominal DH: for tests whose simulated
    cells' arms are the nominal UR10 exactly (the allowance has its own tests,
    tests/api/test_calibrations.py)."""
    return settings.model_copy(update={"arm_length_uncertainty_mm": 0.0, "arm_zero_uncertainty_deg": 0.0})


@pytest.fixture
def client(settings: Settings):
    from fastapi.testclient import TestClient

    from api.main import create_app

    with TestClient(create_app(settings)) as c:
        yield c


@pytest.fixture
def pg_url() -> Iterator[str]:
    """A fresh, empty PostgreSQL database for one test."""
    name = f"handeye_test_{uuid.uuid4().hex[:10]}"
    admin = create_engine(PG_ADMIN_URL, isolation_level="AUTOCOMMIT")
    with admin.connect() as c:
        c.execute(text(f'CREATE DATABASE "{name}"'))
    yield PG_ADMIN_URL.rsplit("/", 1)[0] + f"/{name}"
    with admin.connect() as c:
        c.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
    admin.dispose()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def untrained_policy(spec):
    """A real policy network of the spec's shape with seeded random weights: no training run."""
    import torch

    from services.learning.ppo import ActorCritic, PPOPolicy
    from services.task.env import target_box

    lo, hi = target_box(spec)
    n_act = int((hi > lo).sum())
    torch.manual_seed(0)
    return PPOPolicy(ActorCritic(3 + n_act, n_act), spec.model_dump(mode="json"))


def register_untrained_model(sessions, spec_json: dict, calibration: dict | None = None) -> str:
    """A model straight into the registry (an untrained policy): a model to serve without a
    training run. ``calibration`` is what the worker would store (None: none, as before migration
    0002). Returns the model id."""
    import io

    from services.registry import jobs
    from services.spec import JobSpec
    from services.task.env import model_geometry

    spec = JobSpec.model_validate(spec_json)
    weights = io.BytesIO()
    untrained_policy(spec).save(weights)
    metrics = {
        "success_rate": 0.0,
        "median_error_mm": 50.0,
        "p95_error_mm": 90.0,
        "mean_return": 0.0,
        "return_variance": 0.0,
        "train_seconds": 0.0,
        "episodes": 0,
    }
    with sessions() as session:
        job = jobs.create_job(session, spec.model_dump(mode="json"), None, 1)
        session.commit()
        attempt = jobs.claim(session, job.id, "test")
        assert attempt is not None
        model_id = jobs.succeed(
            session,
            job.id,
            attempt,
            jobs.Registration(
                algorithm="ppo",
                dimension=spec.dimension,
                spec=spec.model_dump(mode="json"),
                metrics=metrics,
                curve={},
                geometry=model_geometry(spec),
                weights=weights.getvalue(),
                artifacts={
                    "curve.png": ("image/png", b"\x89PNG fake"),
                    "recording.mcap": ("application/octet-stream", b"mcap"),
                },
                progress={},
                calibration=calibration,
            ),
        )
        session.commit()
    assert model_id is not None
    return model_id


class RedisServer:
    """A throwaway redis-server of one test, on a free port, that the test may stop and start
    again (the machine's shared Redis is never touched)."""

    def __init__(self, log_dir: Path):
        self.port = free_port()
        self.url = f"redis://127.0.0.1:{self.port}/0"
        self.log_dir = log_dir
        self.proc: subprocess.Popen | None = None

    def start(self) -> None:
        argv = [
            "redis-server",
            "--port",
            str(self.port),
            "--bind",
            "127.0.0.1",
            "--save",
            "",
            "--appendonly",
            "no",
        ]
        log = open(self.log_dir / f"redis-{self.port}.log", "ab")
        self.proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            try:
                if Redis.from_url(self.url, socket_connect_timeout=1).ping():
                    return
            except Exception:
                time.sleep(0.1)
        raise AssertionError(f"redis-server on port {self.port} did not start")

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(timeout=10)


class Service:
    """The API (uvicorn) and workers as real subprocesses of this test."""

    def __init__(self, env: dict[str, str], log_dir: Path):
        self.env = {**os.environ, **env}
        self.log_dir = log_dir
        self.port = free_port()
        self.base_url = f"http://127.0.0.1:{self.port}"
        self.api: subprocess.Popen | None = None
        self.workers: list[subprocess.Popen] = []

    def _spawn(self, name: str, argv: list[str]) -> subprocess.Popen:
        log = open(self.log_dir / f"{name}.log", "ab")
        return subprocess.Popen(argv, cwd=REPO, env=self.env, stdout=log, stderr=subprocess.STDOUT)

    def start_api(self) -> None:
        self.api = self._spawn("api", [sys.executable, "-m", "handeye", "serve", "--port", str(self.port)])
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            assert self.api.poll() is None, self.tail("api")
            try:
                if httpx.get(f"{self.base_url}/healthz", timeout=2).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            time.sleep(0.3)
        raise AssertionError("API did not become healthy:\n" + self.tail("api"))

    def start_worker(self) -> subprocess.Popen:
        worker = self._spawn(f"worker{len(self.workers)}", [sys.executable, "-m", "worker"])
        self.workers.append(worker)
        return worker

    def logs(self, name: str) -> str:
        """Everything the process wrote: what a test looks for in it may be anywhere."""
        path = self.log_dir / f"{name}.log"
        return path.read_text(errors="replace") if path.exists() else ""

    def tail(self, name: str) -> str:
        """The last lines of a process's log, short enough for an assertion's message."""
        return self.logs(name)[-6000:]

    def stop(self) -> None:
        for proc in [*self.workers, self.api]:
            if proc is not None and proc.poll() is None:
                proc.terminate()
        for proc in [*self.workers, self.api]:
            if proc is not None:
                try:
                    proc.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    proc.kill()


@pytest.fixture
def make_service(tmp_path: Path, queue_name: str):
    started: list[Service] = []

    def make(database_url: str = "", **extra: str) -> Service:
        service = Service(service_env(tmp_path / "data", database_url, queue_name, **extra), tmp_path)
        started.append(service)
        return service

    yield make
    for service in started:
        service.stop()


def wait_for_status(base_url: str, job_id: str, statuses: set[str], timeout_s: float) -> dict:
    deadline = time.monotonic() + timeout_s
    while True:
        job = httpx.get(f"{base_url}/jobs/{job_id}", timeout=10).json()
        if job["status"] in statuses:
            return job
        if time.monotonic() > deadline:
            raise AssertionError(f"job {job_id} still {job['status']} after {timeout_s} s: {job}")
        time.sleep(0.5)


@pytest.fixture
def video(tmp_path: Path) -> Path:
    """A video file of known frames for the frame sources' tests (tests/camera_fakes.py)."""
    from tests.camera_fakes import write_video

    return write_video(tmp_path / "run.avi")


def allow_connections(database_url: str, allow: bool) -> None:
    """Cut a PostgreSQL database off for real, or let it be reached again: the server refuses new
    connections to it and terminates the ones it has (the outage tests' fault)."""
    database = database_url.rsplit("/", 1)[-1]  # a URL's database, or a bare name
    admin = create_engine(PG_ADMIN_URL, isolation_level="AUTOCOMMIT")
    with admin.connect() as c:
        c.execute(text(f'ALTER DATABASE "{database}" ALLOW_CONNECTIONS {str(allow).lower()}'))
        if not allow:
            backends = "SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = :d"
            c.execute(text(backends), {"d": database})
    admin.dispose()
