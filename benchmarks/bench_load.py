"""Load on a whole service: many concurrent ``/predict`` clients, big batches, then a burst of jobs
through workers.

    python benchmarks/bench_load.py [--clients 50] [--seconds 60] [--batch 256] [--jobs 20]
        [--workers 2] [--model 3d|1d] [--api-workers 1] [--sim kinematic|physics]

It starts everything it measures and stops it afterwards: a throwaway redis-server on a free
port, the API (uvicorn, as ``handeye serve`` runs it; ``--api-workers N`` runs N API processes)
and the workers as subprocesses, a fresh SQLite registry in a temporary directory; nothing listens
beyond 127.0.0.1 and no other Redis is touched. Bounded: at most 64 clients, 300 s of load, 50
batches and 50 jobs.

1. One job trains the model that ``/predict`` serves (and warms the workers up): ``3d`` (the
   default) the default job's 3-D physics model, to its stop rule (seconds), ``1d`` the tests'
   ``SMALL_JOB`` (1-D kinematic). A few requests then warm the model.
2. ``--clients`` threads (spread over ``--client-processes``) call ``GET /predict`` back to back
   for ``--seconds``, each with targets spread over the model's box: every non-200 answer or
   transport error counts as an error; latency percentiles are over the successful ones.
   ``--sim`` is the answers' (``/predict``'s own default, kinematic, or physics).
3. ``--batch-requests`` ``POST /predict`` of ``--batch`` targets each, one after another (0
   skips): their latency.
4. ``--jobs`` small jobs are submitted at once and drained by ``--workers`` workers (0 skips):
   each must succeed, exactly once (attempt 1, one "job started" log line, one model).

Besides times it reports counts no machine changes: env steps a target (the answers' ``steps``)
and, from the API's batcher at shutdown (one API process only), requests, rounds and policy calls.
Prints a human summary and one JSON line; exits non-zero if any promise was broken.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import sys
import tempfile
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from datetime import datetime
from pathlib import Path

import httpx
import numpy as np

REPO = Path(__file__).resolve().parents[1]
# Run as a script, only benchmarks/ is on the path; tests/jobs.py is under the repository root, and
# the services, the API and the workers are this checkout's (the API subprocess runs this script),
# not whichever one the environment has installed.
sys.path.insert(0, str(REPO))
from services.task.camera import CameraPose  # noqa: E402

# The tests' jobs: the burst is of TINY_JOB (a few seconds: it measures the queue and the workers,
# not learning); ``--model 1d`` serves SMALL_JOB's (trained long enough that most predict episodes
# end before max_steps).
from tests.jobs import SMALL_JOB, TINY_JOB  # noqa: E402

# The default served model: the default job (3-D, physics, the paper's DASS shaping, 2 mm, the
# stop rule 0.99 with a 2 mm median), its final evaluation on 200 held-out targets.
SERVED_3D_JOB = {"budget": {"max_seconds": 240}, "eval_episodes": 200}
SERVED_JOBS = {"3d": SERVED_3D_JOB, "1d": SMALL_JOB}

MAX_CLIENTS, MAX_SECONDS, MAX_JOBS, MAX_BATCHES = 64, 300.0, 50, 50


from stack import Stack, counted, cpu_seconds, machine, wait_final  # noqa: E402


def model_targets(model: dict, n: int, seed: int) -> list[list[float]]:
    """``n`` targets spread over the model's box, as its camera sees them."""
    lo, hi = np.array(model["target_box_base_m"]["lo"]), np.array(model["target_box_base_m"]["hi"])
    camera = CameraPose.from_quaternion(**model["camera_pose_base"])
    return [camera.to_camera(p).tolist() for p in np.random.default_rng(seed).uniform(lo, hi, (n, 3))]


def warm_up(base: str, model: dict, clients: int) -> None:
    """Load the model and build its environments, as a warm service has them."""
    with httpx.Client(base_url=base, timeout=60) as http:
        body = {
            "model_id": model["id"],
            "targets_cam_m": model_targets(model, max(clients, 64), seed=1_000_000),
        }
        http.post("/predict", json=body).raise_for_status()
        for target in body["targets_cam_m"][:5]:
            params = {"model_id": model["id"], "target": ",".join(map(str, target))}
            http.get("/predict", params=params).raise_for_status()


def client_threads(
    base: str, model: dict, ids: list[int], start_at: float, stop_at: float, mode: str, sim: str
) -> tuple[list[float], list[int], list[str], float]:
    """Clients ``ids`` as threads of this process, calling GET /predict back to back from wall
    time ``start_at`` to ``stop_at``: their latencies (s), the answers' steps, the errors and the
    CPU time the process took (s)."""
    latencies: list[float] = []
    steps: list[int] = []
    errors: list[str] = []

    def client(i: int) -> None:
        targets = [",".join(f"{c:.6f}" for c in p) for p in model_targets(model, 256, seed=i)]
        with httpx.Client(base_url=base, timeout=30) as http:
            time.sleep(max(0.0, start_at - time.time()))
            n = 0
            while time.time() < stop_at:
                t0 = time.perf_counter()
                try:
                    params = {"model_id": model["id"], "target": targets[n % 256], "mode": mode, "sim": sim}
                    r = http.get("/predict", params=params)
                    if r.status_code == 200:
                        latencies.append(time.perf_counter() - t0)
                        steps.append(r.json()["steps"])
                    else:
                        errors.append(f"{r.status_code}: {r.text[:200]}")
                except httpx.HTTPError as exc:
                    errors.append(f"{type(exc).__name__}: {exc}")
                n += 1

    cpu0 = time.process_time()
    threads = [threading.Thread(target=client, args=(i,)) for i in ids]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return latencies, steps, errors, time.process_time() - cpu0


def predict_load(
    base: str,
    model: dict,
    clients: int,
    seconds: float,
    api_pid: int,
    mode: str = "policy",
    sim: str = "kinematic",
    client_processes: int = 1,
) -> dict:
    """``clients`` clients for ``seconds``, spread over ``client_processes`` processes: one Python
    process of 50 client threads is itself GIL-bound at a few hundred requests a second, and its
    threads' waits for the GIL would count as the service's latency."""
    spawn = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(client_processes, mp_context=spawn) as pool:
        list(pool.map(time.sleep, [0.0] * client_processes))  # started before the clock
        start_at = time.time() + 1.0
        stop_at = start_at + seconds
        shares = [list(range(clients))[k::client_processes] for k in range(client_processes)]
        futures = [
            pool.submit(client_threads, base, model, ids, start_at, stop_at, mode, sim) for ids in shares
        ]
        time.sleep(max(0.0, start_at - time.time()))
        t0, cpu0 = time.perf_counter(), cpu_seconds(api_pid)
        results = [f.result() for f in futures]
    wall_s, api_cpu_s = time.perf_counter() - t0, cpu_seconds(api_pid) - cpu0
    ok = np.array([x for r in results for x in r[0]]) * 1000
    all_steps = [x for r in results for x in r[1]]
    failures = [e for r in results for e in r[2]]
    return {
        "mode": mode,
        "sim": sim if mode == "policy" else "physics",
        "clients": clients,
        "client_processes": client_processes,
        "seconds": round(wall_s, 1),
        "requests": int(ok.size + len(failures)),
        "errors": len(failures),
        "first_errors": failures[:5],
        "throughput_rps": round(ok.size / wall_s, 1),
        "p50_ms": round(float(np.percentile(ok, 50)), 1) if ok.size else None,
        "p90_ms": round(float(np.percentile(ok, 90)), 1) if ok.size else None,
        "p99_ms": round(float(np.percentile(ok, 99)), 1) if ok.size else None,
        "max_ms": round(float(ok.max()), 1) if ok.size else None,
        "env_steps_per_target": round(float(np.mean(all_steps)), 2) if all_steps else None,
        # The API's own CPU time a request: what the load costs it, whatever else shares the cores.
        "api_cpu_ms_per_request": round(1000 * api_cpu_s / ok.size, 2) if ok.size else None,
        "api_cores_busy": round(api_cpu_s / wall_s, 2),
        # The load generator's own, on the same cores: what it leaves the service.
        "client_cpu_ms_per_request": round(1000 * sum(r[3] for r in results) / max(ok.size, 1), 2),
    }


def predict_batches(base: str, model: dict, batch: int, requests: int, sim: str) -> dict:
    """``requests`` POST /predict of ``batch`` fresh targets each, one after another."""
    latencies, steps, errors = [], [], []
    with httpx.Client(base_url=base, timeout=120) as http:
        for i in range(requests):
            targets = model_targets(model, batch, seed=10_000 + i)
            body = {"model_id": model["id"], "targets_cam_m": targets, "sim": sim}
            t0 = time.perf_counter()
            r = http.post("/predict", json=body)
            if r.status_code != 200:
                errors.append(f"{r.status_code}: {r.text[:200]}")
                continue
            latencies.append(time.perf_counter() - t0)
            steps.append(sum(x["steps"] for x in r.json()["results"]))
    ms = np.array(latencies) * 1000
    return {
        "sim": sim,
        "batch": batch,
        "requests": requests,
        "errors": len(errors),
        "first_errors": errors[:5],
        "p50_ms": round(float(np.percentile(ms, 50)), 1) if ms.size else None,
        "max_ms": round(float(ms.max()), 1) if ms.size else None,
        "targets_per_s": round(batch * ms.size / (ms.sum() / 1000), 1) if ms.size else None,
        "env_steps_per_batch": round(float(np.mean(steps)), 1) if steps else None,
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
    parser.add_argument("--batch", type=int, default=256, help="targets a POST /predict of the batch phase")
    parser.add_argument("--batch-requests", type=int, default=10, help="POST /predict of --batch (0: none)")
    parser.add_argument(
        "--floor-seconds",
        type=float,
        default=10.0,
        help="then as long with mode=transform, no episode: what the HTTP side costs (0: none)",
    )
    parser.add_argument("--jobs", type=int, default=20, help="jobs of the burst (0: no burst)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--model", choices=sorted(SERVED_JOBS), default="3d", help="the served model's job")
    parser.add_argument("--api-workers", type=int, default=1, help="API processes (uvicorn --workers)")
    parser.add_argument(
        "--sim", choices=("kinematic", "physics"), default="kinematic", help="/predict's sim (its default)"
    )
    parser.add_argument(
        "--client-processes", type=int, default=2, help="processes the clients' threads are spread over"
    )
    args = parser.parse_args(argv)
    if not 1 <= args.clients <= MAX_CLIENTS:
        parser.error(f"--clients must be 1..{MAX_CLIENTS}")
    if not 0 < args.seconds <= MAX_SECONDS or not 0 <= args.floor_seconds <= MAX_SECONDS:
        parser.error(f"--seconds must be in (0, {MAX_SECONDS:g}] and --floor-seconds in [0, {MAX_SECONDS:g}]")
    if not 0 <= args.jobs <= MAX_JOBS or not 1 <= args.workers <= 8 or not 1 <= args.api_workers <= 4:
        parser.error(f"--jobs must be 0..{MAX_JOBS}, --workers 1..8 and --api-workers 1..4")
    if not 0 <= args.batch_requests <= MAX_BATCHES or not 1 <= args.batch <= 256:
        parser.error(f"--batch-requests must be 0..{MAX_BATCHES} and --batch 1..256")

    with tempfile.TemporaryDirectory(prefix="bench-load-") as tmp:
        stack = Stack(Path(tmp), args.workers, args.api_workers)
        try:
            model_job_id = httpx.post(f"{stack.base_url}/jobs", json=SERVED_JOBS[args.model]).json()["id"]
            (model_job,) = wait_final(stack.base_url, [model_job_id], timeout_s=300)
            if model_job["status"] != "succeeded":
                raise SystemExit(f"the model job {model_job['status']}: {model_job['error']}")
            model = httpx.get(f"{stack.base_url}/models/{model_job['model_id']}").json()
            warm_up(stack.base_url, model, args.clients)
            counts = [stack.predict_counts(model["id"])]
            predict = predict_load(
                stack.base_url,
                model,
                args.clients,
                args.seconds,
                stack.api_pid,
                sim=args.sim,
                client_processes=args.client_processes,
            )
            counts.append(stack.predict_counts(model["id"]))
            predict["server"] = counted(*counts[-2:])
            floor = None
            if args.floor_seconds and model["calibration"]["status"] == "ok":
                floor = predict_load(
                    stack.base_url,
                    model,
                    args.clients,
                    args.floor_seconds,
                    stack.api_pid,
                    mode="transform",
                    client_processes=args.client_processes,
                )
            batches = predict_batches(stack.base_url, model, args.batch, args.batch_requests, args.sim)
            counts.append(stack.predict_counts(model["id"]))
            batches["server"] = counted(*counts[-2:])
            burst = job_burst(stack, args.jobs, args.workers) if args.jobs else None
        finally:
            stack.stop()

    result = {
        "machine": machine() | {"load_average": os.getloadavg()},
        "model": args.model,
        "model_success_rate": model["metrics"]["success_rate"],
        "api_workers": args.api_workers,
        "sim": args.sim,
        "predict": predict,
        "transform_floor": floor,
        "batches": batches,
        "burst": burst,
    }
    p, b = predict, batches
    print(
        f"/predict (sim={p['sim']}): {p['clients']} clients in {p['client_processes']} processes for "
        f"{p['seconds']} s: {p['requests']} requests, "
        f"{p['errors']} errors, {p['throughput_rps']} req/s, p50 {p['p50_ms']} ms, p99 {p['p99_ms']} ms, "
        f"max {p['max_ms']} ms; {p['env_steps_per_target']} env steps a target; API CPU "
        f"{p['api_cpu_ms_per_request']} ms a request ({p['api_cores_busy']} cores busy); the clients' "
        f"{p['client_cpu_ms_per_request']} ms a request"
    )
    if floor is not None:
        print(
            f"/predict?mode=transform (no episode), {floor['clients']} clients for {floor['seconds']} s: "
            f"{floor['errors']} errors, {floor['throughput_rps']} req/s, p50 {floor['p50_ms']} ms, "
            f"p99 {floor['p99_ms']} ms; API CPU {floor['api_cpu_ms_per_request']} ms a request"
        )
    if args.batch_requests:
        print(
            f"/predict batches: {b['requests']} of {b['batch']} targets: {b['errors']} errors, "
            f"p50 {b['p50_ms']} ms, max {b['max_ms']} ms, {b['targets_per_s']} targets/s, "
            f"{b['env_steps_per_batch']} env steps a batch"
        )
    for phase, c in (("the clients", p["server"]), ("the batches", b["server"])):
        if c and c["requests"]:
            print(
                f"  batcher during {phase}: {c['requests']} requests in {c['rounds']} rounds "
                f"({c['requests_per_round']} a round), {c['policy_calls_per_request']} policy calls a "
                f"request, {c['policy_calls_per_target']} a target, "
                f"{c['env_steps_per_target']} env steps a target"
            )
    broken = bool(p["errors"] or b["errors"] or (floor and floor["errors"]))
    if burst is not None:
        print(
            f"jobs: {burst['jobs']} at once through {burst['workers']} workers: "
            f"{burst['succeeded']} succeeded, {burst['lost']} lost, {len(burst['run_twice'])} run twice, "
            f"{burst['distinct_models']} models, {burst['wall_s']} s"
        )
        broken = broken or bool(
            burst["succeeded"] != burst["jobs"]
            or burst["lost"]
            or burst["run_twice"]
            or burst["attempts_over_1"]
        )
    print(json.dumps(result))
    return 1 if broken else 0


if __name__ == "__main__":
    raise SystemExit(main())
