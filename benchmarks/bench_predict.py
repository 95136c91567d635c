"""``/predict`` latency (p50, p99) and throughput with concurrent clients, against a running server,
or in this process, the former per-target path beside the batched one.

    python benchmarks/bench_predict.py --base-url http://127.0.0.1:8000 [--model-id ID]
        [--clients 4] [--requests 400] [--max-seconds 60] [--batch 1]
    python benchmarks/bench_predict.py --weights policy.pt [--clients 50] [--max-seconds 10]

Loopback only, and bounded: at most 20 000 requests and 300 s, whichever comes first. Without
``--model-id`` it uses the newest model. Targets are spread over the model's box, as its camera
sees them. Prints one JSON line.

With ``--weights`` (a policy file: ``handeye train --out``'s, or a model's ``GET
/models/{id}/weights``) no server is involved: ``services.serving.predict`` is called directly,
and each figure is measured for ``former`` (one episode per target, one batch-1 policy call a
step, as ``predict`` ran before it batched), ``former_pinned`` (the same with the request thread's
torch on one thread, as the API meant it) and ``batched`` (``predict``: vectorised episodes,
concurrent requests coalesced), in the same run: one target alone (alternately), ``--clients``
threads with one target each back to back for ``--max-seconds``, and one batch of ``--batch``
(256 if 1) targets; with policy calls and env steps a target, which no machine changes.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import socket
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import httpx
import numpy as np

from services.serving.loaded_model import LoadedModel, load_model
from services.serving.predict import predict
from services.task.camera import CameraPose

MAX_REQUESTS, MAX_SECONDS = 20_000, 300.0


def loopback(url: str) -> bool:
    host = urlparse(url).hostname or ""
    try:
        return all(ipaddress.ip_address(a[4][0]).is_loopback for a in socket.getaddrinfo(host, None))
    except (socket.gaierror, ValueError):
        return False


def targets_cam_m(model: dict, n: int, seed: int = 0) -> np.ndarray:
    lo, hi = np.array(model["target_box_base_m"]["lo"]), np.array(model["target_box_base_m"]["hi"])
    camera = CameraPose.from_quaternion(**model["camera_pose_base"])
    p_base = np.random.default_rng(seed).uniform(lo, hi, (n, 3))
    return np.array([camera.to_camera(p) for p in p_base])


class Former:
    """``predict``'s policy mode before it batched: per target one episode in a pooled environment,
    one policy call of one row a step, in the request's thread. Counts its policy calls and env
    steps. ``pinned``: the thread's torch is set to one thread first, as the API's lifespan sets
    its own; the API's request threads never were (OpenMP's default team there, one a core)."""

    def __init__(self, loaded: LoadedModel, pinned: bool):
        self.loaded, self.pinned, self.policy_calls, self.env_steps = loaded, pinned, 0, 0
        self._lock = threading.Lock()

    def __call__(self, targets_cam_m: np.ndarray) -> list[dict]:
        import torch

        if self.pinned:
            torch.set_num_threads(1)
        loaded, camera = self.loaded, self.loaded.camera
        answers = []
        for p_cam in targets_cam_m:
            with loaded.env() as env:
                options = {"target_base_m": camera.to_base(p_cam), "camera": camera}
                obs, info = env.reset(seed=loaded.spec.eval_seed, options=options)
                done = False
                while not done:
                    obs, _, terminated, truncated, info = env.step(loaded.policy.act(obs[None])[0])
                    done = terminated or truncated
            with self._lock:
                self.policy_calls += info["steps"]
                self.env_steps += info["steps"]
            answers.append({"joint_goals_rad": info["joints_rad"].tolist(), "steps": int(info["steps"])})
        return answers


class Batched:
    """``predict`` as the service runs it, with its batcher's counts (``sim``: the service's default
    ``kinematic``, or ``physics``, the path the former one-episode-per-target answers ran)."""

    def __init__(self, loaded: LoadedModel, sim: str = "physics"):
        self.loaded, self.sim = loaded, sim

    def __call__(self, targets_cam_m: np.ndarray) -> list[dict]:
        return predict(self.loaded, targets_cam_m, sim=self.sim)

    @property
    def policy_calls(self) -> int:
        return self.loaded.batcher.counts.policy_calls

    @property
    def env_steps(self) -> int:
        return self.loaded.batcher.counts.env_steps


def _counted(path: Former | Batched, run: Callable[[], int]) -> dict[str, Any]:
    """Time ``run`` (which returns how many targets it asked for) and the counts it added."""
    calls, steps = path.policy_calls, path.env_steps
    t0 = time.perf_counter()
    targets = run()
    wall_s = time.perf_counter() - t0
    return {
        "wall_s": wall_s,
        "policy_calls_per_target": round((path.policy_calls - calls) / targets, 3),
        "env_steps_per_target": round((path.env_steps - steps) / targets, 2),
    }


def _concurrent(path: Former | Batched, targets: np.ndarray, clients: int, seconds: float) -> dict[str, Any]:
    latencies: list[list[float]] = [[] for _ in range(clients)]
    start = threading.Barrier(clients)
    stop_at = [0.0]

    def client(i: int) -> None:
        start.wait()
        n = 0
        while time.perf_counter() < stop_at[0]:
            t0 = time.perf_counter()
            path(targets[(i * 97 + n) % len(targets)][None])
            latencies[i].append(time.perf_counter() - t0)
            n += 1

    def run() -> int:
        stop_at[0] = time.perf_counter() + seconds
        threads = [threading.Thread(target=client, args=(i,)) for i in range(clients)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        return sum(map(len, latencies))

    counted = _counted(path, run)
    ms = np.concatenate([np.array(x) for x in latencies]) * 1000
    return counted | {
        "requests_per_s": round(len(ms) / counted.pop("wall_s"), 1),
        "p50_ms": round(float(np.percentile(ms, 50)), 2),
        "p99_ms": round(float(np.percentile(ms, 99)), 2),
    }


def in_process(weights: Path, clients: int, seconds: float, batch: int) -> dict[str, Any]:
    """The module docstring's in-process comparison."""
    import torch

    torch.set_num_threads(1)  # as the API runs it
    raw = weights.read_bytes()
    loaded = load_model("bench", "", raw)
    lo, hi = loaded.box_lo_m, loaded.box_hi_m
    targets = np.array(
        [loaded.camera.to_camera(p) for p in np.random.default_rng(0).uniform(lo, hi, (max(1024, batch), 3))]
    )
    paths: dict[str, Former | Batched] = {
        "former": Former(loaded, pinned=False),
        "former_pinned": Former(loaded, pinned=True),
        "batched": Batched(loaded),
    }
    for path in paths.values():  # warm: environments built for a whole batch
        path(targets[:batch])
    out: dict[str, Any] = {"weights": str(weights), "clients": clients, "batch": batch}
    singles: dict[str, list[float]] = {name: [] for name in paths}
    for i in range(100):  # alternately, so both see the same machine
        for name, path in paths.items():
            t0 = time.perf_counter()
            path(targets[i][None])
            singles[name].append(time.perf_counter() - t0)
    for name, path in paths.items():

        def one_batch(path: Former | Batched = path) -> int:
            return len(path(targets[:batch]))

        batch_run = _counted(path, one_batch)
        out[name] = {
            "one_target_p50_ms": round(float(np.median(singles[name])) * 1000, 2),
            f"batch_{batch}_ms": round(batch_run.pop("wall_s") * 1000, 1),
            f"batch_{batch}": batch_run,
            f"{clients}_clients": _concurrent(path, targets, clients, seconds),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--base-url", default="http://127.0.0.1:8000")
    parser.add_argument("--model-id")
    parser.add_argument("--clients", type=int, default=4)
    parser.add_argument("--requests", type=int, default=400, help="in total, over all clients")
    parser.add_argument("--max-seconds", type=float, default=60.0)
    parser.add_argument("--batch", type=int, default=1, help="targets a request (>1: POST /predict)")
    parser.add_argument("--warmup", type=int, default=10)
    parser.add_argument("--weights", type=Path, help="a policy file: measure in this process, no server")
    args = parser.parse_args(argv)
    if args.weights is not None:
        if not 1 <= args.clients <= 64:
            parser.error("--clients must be 1..64")
        batch = 256 if args.batch == 1 else args.batch
        print(json.dumps(in_process(args.weights, args.clients, min(args.max_seconds, MAX_SECONDS), batch)))
        return 0
    if not loopback(args.base_url):
        parser.error(f"{args.base_url} is not a loopback address; this benchmark only runs locally")
    if not 1 <= args.clients <= 64:
        parser.error("--clients must be 1..64")
    n_requests = min(args.requests, MAX_REQUESTS)
    max_seconds = min(args.max_seconds, MAX_SECONDS)

    with httpx.Client(base_url=args.base_url, timeout=30) as http:
        model_id = args.model_id or next(
            iter(http.get("/models", params={"limit": 1}).json()["items"]), dict[str, Any]()
        ).get("id")
        if model_id is None:
            print("no model registered yet: train one first (scripts/walkthrough.sh)", file=sys.stderr)
            return 1
        model = http.get(f"/models/{model_id}").raise_for_status().json()
    targets = targets_cam_m(model, 1024)

    def request(http: httpx.Client, i: int) -> httpx.Response:
        if args.batch == 1:
            target = ",".join(f"{v:.6f}" for v in targets[i % len(targets)])
            return http.get("/predict", params={"model_id": model_id, "target": target})
        rows = [targets[(i + k) % len(targets)].tolist() for k in range(args.batch)]
        return http.post("/predict", json={"model_id": model_id, "targets_cam_m": rows})

    with httpx.Client(base_url=args.base_url, timeout=30) as http:
        for i in range(args.warmup):  # loads the policy into the server's cache
            request(http, i).raise_for_status()

    latencies_s: list[float] = []
    reached: list[bool] = []
    errors: list[str] = []
    counter = iter(range(n_requests))
    lock = threading.Lock()
    t_start = time.perf_counter()
    deadline = t_start + max_seconds

    def client() -> None:
        with httpx.Client(base_url=args.base_url, timeout=30) as http:
            while time.perf_counter() < deadline:
                with lock:
                    i = next(counter, None)
                if i is None:
                    return
                t0 = time.perf_counter()
                r = request(http, i)
                dt = time.perf_counter() - t0
                with lock:
                    if r.status_code != 200:
                        errors.append(f"{r.status_code}: {r.text[:200]}")
                        continue
                    latencies_s.append(dt)
                    body = r.json()
                    reached.extend(
                        [body["reached"]] if args.batch == 1 else [x["reached"] for x in body["results"]]
                    )

    threads = [threading.Thread(target=client) for _ in range(args.clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall_s = time.perf_counter() - t_start
    lat_ms = np.array(latencies_s) * 1000
    print(
        json.dumps(
            {
                "base_url": args.base_url,
                "model_id": model_id,
                "clients": args.clients,
                "batch": args.batch,
                "requests_ok": len(latencies_s),
                "errors": len(errors),
                "first_error": errors[0] if errors else None,
                "wall_s": round(wall_s, 3),
                "latency_p50_ms": round(float(np.percentile(lat_ms, 50)), 3) if len(lat_ms) else None,
                "latency_p99_ms": round(float(np.percentile(lat_ms, 99)), 3) if len(lat_ms) else None,
                "throughput_rps": round(len(latencies_s) / wall_s, 1),
                "targets_per_s": round(len(reached) / wall_s, 1),
                "reached_fraction": round(float(np.mean(reached)), 4) if reached else None,
            }
        )
    )
    return 0 if not errors else 1


if __name__ == "__main__":
    raise SystemExit(main())
