"""Load on a whole service: many concurrent ``/predict`` clients, then a burst of jobs through workers.

    python benchmarks/bench_load.py [--clients 50] [--seconds 60] [--jobs 20] [--workers 2]

It starts everything it measures and stops it afterwards: a throwaway redis-server on a free
port, the API (uvicorn) and the workers as subprocesses, a fresh SQLite registry in a temporary
directory; nothing listens beyond 127.0.0.1 and no other Redis is touched. Bounded: at most 64
clients, 300 s of load and 50 jobs.

1. One small job trains the model that ``/predict`` serves (and warms the workers up).
2. ``--clients`` threads call ``GET /predict`` back to back for ``--seconds``, each with targets
   spread over the model's box: every non-200 answer or transport error counts as an error;
   latency percentiles are over the successful ones.
3. ``--jobs`` small jobs are submitted at once and drained by ``--workers`` workers: each must
   succeed, exactly once (attempt 1, one "job started" log line, one model).

Prints a human summary and one JSON line; exits non-zero if any promise was broken.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import subprocess
import sys
import tempfile
import threading
import time
from datetime import datetime
from pathlib import Path

import httpx
import numpy as np

from services.task.camera import CameraPose

REPO = Path(__file__).resolve().parents[1]
# Run as a script, only benchmarks/ is on the path; tests/jobs.py is under the repository root.
sys.path.insert(0, str(REPO))
# The tests' jobs: the burst is of TINY_JOB (a few seconds: it measures the queue and the workers,
# not learning); the served model is SMALL_JOB's (trained long enough that most predict episodes
# end before max_steps).
from tests.jobs import SMALL_JOB, TINY_JOB  # noqa: E402

MAX_CLIENTS, MAX_SECONDS, MAX_JOBS = 64, 300.0, 50
FINAL = {"succeeded", "failed", "cancelled"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def machine() -> dict:
    model = ""
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        model = next(
            (
                line.split(":", 1)[1].strip()
                for line in cpuinfo.read_text().splitlines()
                if line.startswith("model name")
            ),
            "",
        )
    return {
        "cpus": os.cpu_count(),
        "cpu": model or platform.processor(),
        "python": platform.python_version(),
        "system": f"{platform.system()} {platform.release()}",
    }


class Stack:
    """redis-server, the API and the workers, on loopback, in a temporary directory."""

    def __init__(self, workdir: Path, workers: int):
        self.workdir = workdir
        redis_port, self.api_port = free_port(), free_port()
        self.base_url = f"http://127.0.0.1:{self.api_port}"
        self.env = {
            **os.environ,
            "HANDEYE_DATA_DIR": str(workdir / "data"),
            "HANDEYE_DATABASE_URL": "",
            "HANDEYE_REDIS_URL": f"redis://127.0.0.1:{redis_port}/0",
            "HANDEYE_QUEUE_NAME": "bench-load",
            "HANDEYE_API_KEY": "",
            "HANDEYE_MAX_QUEUED_JOBS": str(MAX_JOBS + 1),
        }
        self.procs: list[subprocess.Popen] = []
        self._spawn(
            "redis",
            [
                "redis-server",
                "--port",
                str(redis_port),
                "--bind",
                "127.0.0.1",
                "--save",
                "",
                "--appendonly",
                "no",
            ],
        )
        self._spawn(
            "api",
            [sys.executable, "-m", "handeye", "serve", "--host", "127.0.0.1", "--port", str(self.api_port)],
        )
        for i in range(workers):
            self._spawn(f"worker{i}", [sys.executable, "-m", "worker"])
        self._wait_healthy(workers)

    def _spawn(self, name: str, argv: list[str]) -> None:
        log = open(self.workdir / f"{name}.log", "ab")
        self.procs.append(
            subprocess.Popen(argv, cwd=REPO, env=self.env, stdout=log, stderr=subprocess.STDOUT)
        )

    def _wait_healthy(self, workers: int) -> None:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            try:
                health = httpx.get(f"{self.base_url}/healthz", timeout=2)
                if health.status_code == 200 and f"{workers} workers" in health.json()["redis"]["detail"]:
                    return
            except httpx.TransportError:
                pass
            time.sleep(0.5)
        raise SystemExit(f"the service did not come up; logs in {self.workdir}")

    def worker_logs(self) -> str:
        return "".join(p.read_text(errors="replace") for p in self.workdir.glob("worker*.log"))

    def stop(self) -> None:
        for proc in reversed(self.procs):
            proc.terminate()
        for proc in self.procs:
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()


def wait_final(base: str, job_ids: list[str], timeout_s: float) -> list[dict]:
    deadline = time.monotonic() + timeout_s
    with httpx.Client(base_url=base, timeout=30) as client:
        while True:
            jobs = [client.get(f"/jobs/{i}").json() for i in job_ids]
            if all(j["status"] in FINAL for j in jobs) or time.monotonic() > deadline:
                return jobs
            time.sleep(1)


def predict_load(base: str, model: dict, clients: int, seconds: float) -> dict:
    lo, hi = np.array(model["target_box_base_m"]["lo"]), np.array(model["target_box_base_m"]["hi"])
    camera = CameraPose.from_quaternion(**model["camera_pose_base"])
    latencies: list[list[float]] = [[] for _ in range(clients)]
    errors: list[list[str]] = [[] for _ in range(clients)]
    start = threading.Barrier(clients + 1)
    stop_at = [0.0]

    def client(i: int) -> None:
        rng = np.random.default_rng(i)
        targets = [",".join(f"{c:.6f}" for c in camera.to_camera(p)) for p in rng.uniform(lo, hi, (256, 3))]
        with httpx.Client(base_url=base, timeout=30) as http:
            start.wait()
            n = 0
            while time.perf_counter() < stop_at[0]:
                t0 = time.perf_counter()
                try:
                    r = http.get("/predict", params={"model_id": model["id"], "target": targets[n % 256]})
                    if r.status_code == 200:
                        latencies[i].append(time.perf_counter() - t0)
                    else:
                        errors[i].append(f"{r.status_code}: {r.text[:200]}")
                except httpx.HTTPError as exc:
                    errors[i].append(f"{type(exc).__name__}: {exc}")
                n += 1

    threads = [threading.Thread(target=client, args=(i,)) for i in range(clients)]
    for t in threads:
        t.start()
    stop_at[0] = time.perf_counter() + seconds
    t0 = time.perf_counter()
    start.wait()
    for t in threads:
        t.join()
    wall_s = time.perf_counter() - t0
    ok = np.array([x for per in latencies for x in per]) * 1000
    failures = [e for per in errors for e in per]
    return {
        "clients": clients,
        "seconds": round(wall_s, 1),
        "requests": int(ok.size + len(failures)),
        "errors": len(failures),
        "first_errors": failures[:5],
        "throughput_rps": round(ok.size / wall_s, 1),
        "p50_ms": round(float(np.percentile(ok, 50)), 1) if ok.size else None,
        "p90_ms": round(float(np.percentile(ok, 90)), 1) if ok.size else None,
        "p99_ms": round(float(np.percentile(ok, 99)), 1) if ok.size else None,
        "max_ms": round(float(ok.max()), 1) if ok.size else None,
    }


def job_burst(stack: Stack, n_jobs: int, workers: int) -> dict:
    barrier = threading.Barrier(n_jobs)
    ids: list[str | None] = [None] * n_jobs
    answers: list[int] = [0] * n_jobs

    def submit(i: int) -> None:
        with httpx.Client(base_url=stack.base_url, timeout=60) as http:
            barrier.wait()
            r = http.post(
                "/jobs", json={**TINY_JOB, "seed": 100 + i}, headers={"Idempotency-Key": f"burst-{i}"}
            )
            answers[i] = r.status_code
            ids[i] = r.json().get("id") if r.status_code == 202 else None

    t0 = time.perf_counter()
    threads = [threading.Thread(target=submit, args=(i,)) for i in range(n_jobs)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    submitted = [i for i in ids if i]
    jobs = wait_final(stack.base_url, submitted, timeout_s=60 + 30 * n_jobs)
    wall_s = time.perf_counter() - t0
    started = [line for line in stack.worker_logs().splitlines() if '"job started"' in line]
    runs = {job_id: sum(job_id in line for line in started) for job_id in submitted}
    models = {j["model_id"] for j in jobs if j["model_id"]}
    run_s = [
        (datetime.fromisoformat(j["finished_at"]) - datetime.fromisoformat(j["started_at"])).total_seconds()
        for j in jobs
        if j["started_at"] and j["finished_at"]
    ]
    return {
        "jobs": n_jobs,
        "workers": workers,
        "accepted": sum(a == 202 for a in answers),
        "succeeded": sum(j["status"] == "succeeded" for j in jobs),
        "not_succeeded": [(j["id"], j["status"], j["error"]) for j in jobs if j["status"] != "succeeded"],
        "lost": n_jobs - len(submitted),
        "run_twice": sorted(i for i, n in runs.items() if n != 1),
        "attempts_over_1": sorted(j["id"] for j in jobs if j["attempt"] != 1),
        "distinct_models": len(models),
        "wall_s": round(wall_s, 1),
        "mean_job_run_s": round(float(np.mean(run_s)), 2) if run_s else None,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--clients", type=int, default=50)
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--jobs", type=int, default=20)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args(argv)
    if not 1 <= args.clients <= MAX_CLIENTS:
        parser.error(f"--clients must be 1..{MAX_CLIENTS}")
    if not 0 < args.seconds <= MAX_SECONDS:
        parser.error(f"--seconds must be in (0, {MAX_SECONDS:g}]")
    if not 1 <= args.jobs <= MAX_JOBS or not 1 <= args.workers <= 8:
        parser.error(f"--jobs must be 1..{MAX_JOBS} and --workers 1..8")

    with tempfile.TemporaryDirectory(prefix="bench-load-") as tmp:
        stack = Stack(Path(tmp), args.workers)
        try:
            model_job_id = httpx.post(f"{stack.base_url}/jobs", json=SMALL_JOB).json()["id"]
            (model_job,) = wait_final(stack.base_url, [model_job_id], timeout_s=300)
            if model_job["status"] != "succeeded":
                raise SystemExit(f"the model job {model_job['status']}: {model_job['error']}")
            model = httpx.get(f"{stack.base_url}/models/{model_job['model_id']}").json()
            predict = predict_load(stack.base_url, model, args.clients, args.seconds)
            burst = job_burst(stack, args.jobs, args.workers)
        finally:
            stack.stop()

    result = {
        "machine": machine(),
        "model_success_rate": model["metrics"]["success_rate"],
        "predict": predict,
        "burst": burst,
    }
    p, b = predict, burst
    print(
        f"/predict: {p['clients']} clients for {p['seconds']} s: {p['requests']} requests, "
        f"{p['errors']} errors, {p['throughput_rps']} req/s, p50 {p['p50_ms']} ms, p99 {p['p99_ms']} ms, "
        f"max {p['max_ms']} ms"
    )
    print(
        f"jobs: {b['jobs']} at once through {b['workers']} workers: {b['succeeded']} succeeded, "
        f"{b['lost']} lost, {len(b['run_twice'])} run twice, {b['distinct_models']} models, {b['wall_s']} s"
    )
    print(json.dumps(result))
    broken = p["errors"] or b["succeeded"] != b["jobs"] or b["lost"] or b["run_twice"] or b["attempts_over_1"]
    return 1 if broken else 0


if __name__ == "__main__":
    raise SystemExit(main())
