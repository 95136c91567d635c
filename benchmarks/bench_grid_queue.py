"""The paper's quick grid through the queue: one worker against two, and the in-process grid.

    python benchmarks/bench_grid_queue.py [--max-episodes 200] [--algorithms ...] [--dimensions ...]
        [--pg-admin-url postgresql+psycopg2://postgres@127.0.0.1:5432/postgres]
        [--out benchmarks/results/grid_queue.json]

The grid is QUICK (Tables 2-4: 4 algorithms x 3 shapings x 3 dimensions x seed 0, kinematic,
200 held-out episodes) with an episode budget instead of its 30 s wall-time one, so every run is
deterministic and the three ways of running it must give the same tables. For each of 1 and 2
workers it starts a throwaway redis-server (one for both, a queue each), a fresh PostgreSQL
database (created and dropped here), the API (``handeye serve``) and the workers as processes,
every process on a data directory of its own (they share only PostgreSQL and Redis, as workers on
other hosts would), then runs ``handeye experiment --queue``'s client (``run_on_service``) and
times it from POST to the last figure. Then the same grid in-process (``run_grid``, two
processes). It reports the wall times, their ratio (floor: 2 workers <= 0.6 x 1 worker), env
steps and episodes (from the registered models), the load average around each run, and whether
the three tables.md are identical. Prints a summary and writes JSON; exits 1 if a floor fails.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
import uuid
from dataclasses import replace
from pathlib import Path
from typing import Any

import httpx
from sqlalchemy import create_engine, text

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # this checkout's services, API and workers (see stack.py)
from stack import free_port, wait_healthy, write_result  # noqa: E402

from handeye.experiment_queue import run_on_service  # noqa: E402
from services.learning.experiment import QUICK, Grid, run_grid  # noqa: E402

RATIO_FLOOR = 0.6
PG_ADMIN_URL = "postgresql+psycopg2://postgres@127.0.0.1:5432/postgres"


def load() -> float:
    """The 1-minute load average."""
    return os.getloadavg()[0]


def source_sha256() -> str:
    """A hash of the code the runs import (services/, worker/, api/): equal tables need equal code,
    and on a tree others edit meanwhile a run that started on other code is named, not hidden."""
    digest = hashlib.sha256()
    for path in sorted(p for d in ("services", "worker", "api") for p in (REPO / d).rglob("*.py")):
        digest.update(path.relative_to(REPO).as_posix().encode() + b"\0" + path.read_bytes())
    return digest.hexdigest()[:16]


class QueueStack:
    """redis (shared), a fresh PostgreSQL database, the API and ``workers`` workers, each process
    with its own data directory under ``workdir``."""

    def __init__(self, workdir: Path, workers: int, redis_url: str, admin_url: str) -> None:
        self.workdir, self.admin_url = workdir, admin_url
        self.database = f"handeye_bench_{uuid.uuid4().hex[:10]}"
        with create_engine(admin_url, isolation_level="AUTOCOMMIT").connect() as c:
            c.execute(text(f'CREATE DATABASE "{self.database}"'))
        self.port = free_port()
        self.base_url = f"http://127.0.0.1:{self.port}"
        self.env = {
            **os.environ,
            "HANDEYE_DATABASE_URL": admin_url.rsplit("/", 1)[0] + f"/{self.database}",
            "HANDEYE_REDIS_URL": redis_url,
            "HANDEYE_QUEUE_NAME": f"bench-grid-{workers}",
            "HANDEYE_API_KEY": "",
            "OMP_NUM_THREADS": "1",
        }
        self.procs: list[subprocess.Popen] = []
        try:
            self._spawn("api", [sys.executable, "-m", "handeye", "serve", "--port", str(self.port)])
            self._wait_healthy(0)
            for i in range(workers):
                self._spawn(f"worker{i}", [sys.executable, "-m", "worker"])
            self._wait_healthy(workers)
        except BaseException:
            self.stop()  # nothing of a stack that did not come up is left running
            raise

    def _spawn(self, name: str, argv: list[str]) -> None:
        data = self.workdir / f"data-{name}"  # no process sees another's files
        log = open(self.workdir / f"{name}.log", "ab")
        env = {**self.env, "HANDEYE_DATA_DIR": str(data)}
        self.procs.append(subprocess.Popen(argv, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT))

    def _wait_healthy(self, workers: int) -> None:
        wait_healthy(self.base_url, workers, self.procs, self.workdir, timeout_s=180)

    def stop(self) -> None:
        for proc in reversed(self.procs):
            proc.terminate()
        for proc in self.procs:
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
        with create_engine(self.admin_url, isolation_level="AUTOCOMMIT").connect() as c:
            c.execute(text(f'DROP DATABASE IF EXISTS "{self.database}" WITH (FORCE)'))


def through_queue(grid: Grid, workers: int, workdir: Path, redis_url: str, admin_url: str) -> dict[str, Any]:
    """The grid through a fresh service with ``workers`` workers: wall time, samples, the tables."""
    code = source_sha256()
    stack = QueueStack(workdir, workers, redis_url, admin_url)
    try:
        out = workdir / "out"
        load_before = load()
        t0 = time.perf_counter()
        report = run_on_service(grid, stack.base_url, None, out, progress=False, poll_s=0.5)
        wall_s = time.perf_counter() - t0
        load_after = load()
        models = [
            httpx.get(f"{stack.base_url}/models/{c['model_id']}", timeout=30).json()
            for c in report["cells"]
            if c["model_id"]
        ]
        jobs = [httpx.get(f"{stack.base_url}/jobs/{c['job_id']}", timeout=30).json() for c in report["cells"]]
        workers_used = sorted({j["worker"] for j in jobs if j["worker"]})
    finally:
        stack.stop()
    return {
        "workers": workers,
        "source_sha256": code,
        "wall_s": round(wall_s, 1),
        "load_before": round(load_before, 2),
        "load_after": round(load_after, 2),
        "succeeded": report["progress"]["succeeded"],
        "failed": report["progress"]["failed"],
        "env_steps": sum(m["metrics"]["env_steps"] for m in models),
        "episodes": sum(m["metrics"]["episodes"] for m in models),
        "train_seconds": round(sum(m["metrics"]["train_seconds"] for m in models), 1),
        "worker_processes_used": len(workers_used),
        "tables_md": (out / "tables.md").read_text(),
    }


def in_process(grid: Grid, workdir: Path) -> dict[str, Any]:
    """The same grid as ``handeye experiment`` runs it: two processes on this machine."""
    out = workdir / "out"
    code = source_sha256()
    load_before = load()
    t0 = time.perf_counter()
    rows = run_grid(grid, out, workers=2, progress=False)
    wall_s = time.perf_counter() - t0
    return {
        "workers": 2,
        "source_sha256": code,
        "wall_s": round(wall_s, 1),
        "load_before": round(load_before, 2),
        "load_after": round(load(), 2),
        "env_steps": sum(r["metrics"]["env_steps"] for r in rows),
        "episodes": sum(r["metrics"]["episodes"] for r in rows),
        "tables_md": (out / "tables.md").read_text(),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--max-episodes", type=int, default=200, help="every run's episode budget")
    parser.add_argument("--algorithms", nargs="+", default=list(QUICK.algorithms))
    parser.add_argument("--shapings", nargs="+", default=list(QUICK.shapings))
    parser.add_argument("--dimensions", nargs="+", type=int, default=list(QUICK.dimensions))
    parser.add_argument("--pg-admin-url", default=PG_ADMIN_URL)
    parser.add_argument("--skip-in-process", action="store_true", help="compare the two queue runs only")
    parser.add_argument("--out", default=str(REPO / "benchmarks/results/grid_queue.json"))
    args = parser.parse_args(argv)
    # SIGTERM unwinds like Ctrl-C, so the finally clauses stop every process and drop the databases.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))

    # QUICK with an episode budget and a wall-time one no run reaches: deterministic runs.
    grid = replace(
        QUICK,
        algorithms=tuple(args.algorithms),
        shapings=tuple(args.shapings),
        dimensions=tuple(args.dimensions),
        max_episodes=args.max_episodes,
        max_seconds=3600.0,
    )
    print(f"{len(grid.cells())} runs, {args.max_episodes} episodes each; load {load():.2f}", flush=True)
    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="bench-grid-queue-") as tmp:
        work = Path(tmp)
        redis_port = free_port()
        redis_argv = ["redis-server", "--port", str(redis_port), "--bind", "127.0.0.1", "--save", ""]
        redis = subprocess.Popen([*redis_argv, "--appendonly", "no"], stdout=subprocess.DEVNULL)
        try:
            time.sleep(0.5)
            redis_url = f"redis://127.0.0.1:{redis_port}/0"
            for workers in (1, 2):
                (work / f"queue{workers}").mkdir()
                run = through_queue(grid, workers, work / f"queue{workers}", redis_url, args.pg_admin_url)
                results[f"queue_{workers}_worker"] = run
                print(
                    f"queue, {workers} worker(s): {run['wall_s']} s, {run['succeeded']} succeeded, "
                    f"{run['env_steps']} env steps, {run['episodes']} episodes, load "
                    f"{run['load_before']}-{run['load_after']}",
                    flush=True,
                )
        finally:
            redis.terminate()
            redis.wait(timeout=10)
        if not args.skip_in_process:
            (work / "inline").mkdir()
            run = in_process(grid, work / "inline")
            results["in_process_2"] = run
            loads = f"{run['load_before']}-{run['load_after']}"
            print(f"in-process, 2 processes: {run['wall_s']} s, load {loads}")

    one, two = results["queue_1_worker"], results["queue_2_worker"]
    ratio = two["wall_s"] / one["wall_s"]
    tables = {name: r["tables_md"] for name, r in results.items()}
    reference = tables.get("in_process_2", tables["queue_1_worker"])
    identical = {name: t == reference for name, t in tables.items()}
    floors = {
        "ratio_2_to_1_le_0.6": ratio <= RATIO_FLOOR,
        "every_run_succeeded": one["failed"] == two["failed"] == 0,
        "tables_identical": all(identical.values()),
        "two_worker_processes_used": two["worker_processes_used"] == 2,
    }
    print(f"ratio 2/1 workers: {ratio:.3f} (floor <= {RATIO_FLOOR}); tables identical: {identical}")
    print(f"floors: {floors}")
    write_result(
        args.out,
        args,
        runs=len(grid.cells()),
        results=results,
        ratio_2_to_1=round(ratio, 3),
        tables_identical=identical,
        same_source=len({r["source_sha256"] for r in results.values()}) == 1,
        floors=floors,
    )
    print(json.dumps({"ratio_2_to_1": round(ratio, 3), "floors": floors}))
    return 0 if all(floors.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
