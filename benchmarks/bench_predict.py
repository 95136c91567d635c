"""``/predict`` latency (p50, p99) and throughput with concurrent clients, against a running server.

    python benchmarks/bench_predict.py --base-url http://127.0.0.1:8000 [--model-id ID]
        [--clients 4] [--requests 400] [--max-seconds 60] [--batch 1]

Loopback only, and bounded: at most 20 000 requests and 300 s, whichever comes first. Without
``--model-id`` it uses the newest model. Targets are spread over the model's box, as its camera
sees them. Prints one JSON line.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import socket
import sys
import threading
import time
from typing import Any
from urllib.parse import urlparse

import httpx
import numpy as np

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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--base-url", default="http://127.0.0.1:8000")
    parser.add_argument("--model-id")
    parser.add_argument("--clients", type=int, default=4)
    parser.add_argument("--requests", type=int, default=400, help="in total, over all clients")
    parser.add_argument("--max-seconds", type=float, default=60.0)
    parser.add_argument("--batch", type=int, default=1, help="targets a request (>1: POST /predict)")
    parser.add_argument("--warmup", type=int, default=10)
    args = parser.parse_args(argv)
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
