"""The service stack a benchmark runs and what it writes: a throwaway redis-server on a free port,
the API (as ``handeye serve`` runs it) and the workers as subprocesses over a fresh registry in a
temporary directory (:class:`Stack`), and the JSON result file with the command and the machine
(:func:`write_result`). Nothing listens beyond 127.0.0.1 and no other Redis is touched.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx

REPO = Path(__file__).resolve().parents[1]
# Run as a script, only benchmarks/ is on the path; tests/jobs.py is under the repository root, and
# the services, the API and the workers are this checkout's (the API subprocess runs this script),
# not whichever one the environment has installed.
sys.path.insert(0, str(REPO))

FINAL = {"succeeded", "failed", "cancelled"}
MAX_QUEUED_JOBS = 51  # above any benchmark's burst (bench_load's at most 50 jobs), below a runaway


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def write_result(out: str, args: Any, **fields: Any) -> None:
    """A benchmark's JSON result at ``out``: the command that made it, the machine, its arguments
    and ``fields``."""
    result = {"command": "python " + " ".join(sys.argv), "machine": machine(), "args": vars(args), **fields}
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    Path(out).write_text(json.dumps(result, indent=1))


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


def wait_healthy(
    base_url: str, workers: int, procs: list[subprocess.Popen], workdir: Path, timeout_s: float
) -> None:
    """Until /healthz is 200 with ``workers`` workers on the queue; a process of ``procs`` that
    exits meanwhile, or the timeout, ends the benchmark naming the logs."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        dead = [p.args for p in procs if p.poll() is not None]
        if dead:
            raise SystemExit(f"{dead} exited at start-up; logs in {workdir}")
        try:
            health = httpx.get(f"{base_url}/healthz", timeout=2)
            if health.status_code == 200 and f"{workers} workers" in health.json()["redis"]["detail"]:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.5)
    raise SystemExit(f"the service did not come up with {workers} workers; logs in {workdir}")


class Stack:
    """redis-server, the API and the workers, on loopback, in a temporary directory."""

    def __init__(self, workdir: Path, workers: int, api_workers: int = 1, env: dict[str, str] | None = None):
        self.workdir, self.api_workers = workdir, api_workers
        self.counts_path = workdir / "predict_counts.json"
        redis_port, self.api_port = free_port(), free_port()
        self.base_url = f"http://127.0.0.1:{self.api_port}"
        self.env = {
            **os.environ,
            "HANDEYE_DATA_DIR": str(workdir / "data"),
            "HANDEYE_DATABASE_URL": "",
            "HANDEYE_REDIS_URL": f"redis://127.0.0.1:{redis_port}/0",
            "HANDEYE_QUEUE_NAME": "bench-load",
            "HANDEYE_API_KEY": "",
            "HANDEYE_MAX_QUEUED_JOBS": str(MAX_QUEUED_JOBS),
            **(env or {}),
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
        # The schema first: N API processes would otherwise each migrate the fresh database at once.
        subprocess.run(
            [sys.executable, "-m", "handeye", "db", "upgrade"],
            cwd=REPO,
            env=self.env,
            check=True,
            capture_output=True,
        )
        serve = [str(self.api_port), str(api_workers), str(self.counts_path)]
        self._spawn("api", [sys.executable, str(Path(__file__).resolve()), "serve-api", *serve])
        self.api_pid = self.procs[-1].pid
        for i in range(workers):
            self._spawn(f"worker{i}", [sys.executable, "-m", "worker"])
        self._wait_healthy(workers)

    def _spawn(self, name: str, argv: list[str]) -> None:
        log = open(self.workdir / f"{name}.log", "ab")
        self.procs.append(
            subprocess.Popen(argv, cwd=REPO, env=self.env, stdout=log, stderr=subprocess.STDOUT)
        )

    def _wait_healthy(self, workers: int) -> None:
        wait_healthy(self.base_url, workers, self.procs, self.workdir, timeout_s=120)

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

    def predict_counts(self, model_id: str) -> dict | None:
        """What the API's batcher for ``model_id`` has done so far (``Counts``), asked of the API
        process by SIGUSR1 (None: several API processes, or a version without a batcher)."""
        if self.api_workers > 1:
            return None
        self.counts_path.unlink(missing_ok=True)
        os.kill(self.api_pid, signal.SIGUSR1)
        deadline = time.monotonic() + 10
        while not self.counts_path.exists() and time.monotonic() < deadline:
            time.sleep(0.02)
        counts = json.loads(self.counts_path.read_text()) if self.counts_path.exists() else {}
        return counts.get(model_id)


def cpu_seconds(pid: int) -> float:
    """CPU time (user + system) a process and its live descendants have used, from /proc."""
    tick = os.sysconf("SC_CLK_TCK")
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    except OSError:  # gone, or no /proc
        return 0.0
    own = (int(fields[11]) + int(fields[12])) / tick  # utime, stime
    return own + sum(cpu_seconds(int(c)) for c in children)


def serve_api(port: int, api_workers: int, counts_path: Path) -> None:
    """The API as ``handeye serve`` runs it; with one process, on SIGUSR1 it writes what each
    loaded model's batcher has done to ``counts_path``."""
    import uvicorn

    from api.main import create_app
    from services.settings import configure_logging, get_settings

    configure_logging(get_settings())
    if api_workers > 1:
        uvicorn.run(
            "api.main:create_app",
            factory=True,
            host="127.0.0.1",
            port=port,
            workers=api_workers,
            log_config=None,
        )
        return
    app = create_app()
    signal.signal(signal.SIGUSR1, lambda *_: write_counts(app, counts_path))
    uvicorn.run(app, host="127.0.0.1", port=port, log_config=None)


def write_counts(app, counts_path: Path) -> None:
    # getattr: the same script also measures a version from before the batcher, for comparison.
    loaded = getattr(getattr(app.state, "policies", None), "loaded", list)
    counts = {m.model_id: dataclasses.asdict(m.batcher.counts) for m in loaded() if hasattr(m, "batcher")}
    partial = counts_path.with_suffix(".part")
    partial.write_text(json.dumps(counts))
    partial.rename(counts_path)  # whole or not at all for the reader


def counted(before: dict | None, after: dict | None) -> dict | None:
    """What the batcher did between two ``predict_counts``, with its ratios."""
    if before is None or after is None:
        return None
    d = {k: after[k] - before[k] for k in after}
    if not d["requests"]:
        return d
    return d | {
        "requests_per_round": round(d["requests"] / d["rounds"], 2),
        "policy_calls_per_request": round(d["policy_calls"] / d["requests"], 3),
        "policy_calls_per_target": round(d["policy_calls"] / d["targets"], 3),
        "env_steps_per_target": round(d["env_steps"] / d["targets"], 2),
    }


def wait_final(base: str, job_ids: list[str], timeout_s: float) -> list[dict]:
    deadline = time.monotonic() + timeout_s
    with httpx.Client(base_url=base, timeout=30) as client:
        while True:
            jobs = [client.get(f"/jobs/{i}").json() for i in job_ids]
            if all(j["status"] in FINAL for j in jobs) or time.monotonic() > deadline:
                return jobs
            time.sleep(1)


if __name__ == "__main__":
    if sys.argv[1:2] == ["serve-api"]:  # the API subprocess Stack starts
        port, api_workers, counts_path = sys.argv[2:5]
        serve_api(int(port), int(api_workers), Path(counts_path))
        raise SystemExit(0)
    raise SystemExit("benchmarks/stack.py is a library; run one of the benchmarks")
