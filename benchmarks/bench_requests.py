"""What the largest request the service allows costs it: time and the API process's peak memory
for each calibration route at the sample limit, over HTTP as a client sends it, and how soon a
request stops once its client has gone.

    python benchmarks/bench_requests.py [--samples 10000] [--repeats 3]
        [--out benchmarks/results/requests.json]

It starts the API (as ``handeye serve`` runs it; no worker) over a fresh SQLite registry and a
throwaway redis-server (:class:`stack.Stack`). The samples are a synthetic cell's: a camera the
benchmark places, tips over the UR10's 3-D box with one camera-and-markers covariance each (0.02 mm
across, 0.7 mm along the line of sight), seen with that noise. Each route is asked ``--repeats``
times; the time is the client's, request sent to answer read (median, min, max), the memory the
API process's peak resident set during that route's requests above its resident set before them
(``VmHWM`` reset through ``/proc/<pid>/clear_refs``). Then one weighted ``POST /calibrations`` is
sent and its client leaves after 0.5 s: the seconds until the API logs that its work stopped.
Last, with ``HANDEYE_API_KEY`` set, bodies without the key to keyed endpoints (invalid UTF-8,
malformed JSON, 10 MB of JSON, each ``--repeats`` x 10 times): the time to their 401.
"""

from __future__ import annotations

import argparse
import re
import statistics
import sys
import tempfile
import time
from datetime import datetime
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from stack import REPO, Stack, write_result

sys.path.insert(0, str(REPO))

from services.robot import kinematics, workspace  # noqa: E402
from services.spec import CameraSpec, JobSpec  # noqa: E402
from services.task.env import target_box  # noqa: E402

COV_MM2 = [[0.0004, 0.0, 0.0], [0.0, 0.0004, 0.0], [0.0, 0.0, 0.49]]


def cell_samples(n: int, seed: int, weighted: bool) -> list[dict]:
    """A client's samples of a camera it placed: IK of random points of the box, seen with noise."""
    camera = CameraSpec().pose().moved((4, -3, 6), (0.04, -0.02, 0.03))
    lo, hi = target_box(JobSpec())
    home = workspace.home_joints_rad(3)
    rng = np.random.default_rng(seed)
    chol = np.linalg.cholesky(np.array(COV_MM2) * 1e-6)
    samples = []
    for p_base_m in rng.uniform(lo, hi, (n, 3)):
        q = kinematics.ik(p_base_m, home)
        seen = camera.to_camera(kinematics.fk(q)[0]) + chol @ rng.normal(size=3)
        sample = {"tip_cam_m": seen.tolist(), "joints_rad": q.tolist()}
        if weighted:
            sample["tip_cov_cam_mm2"] = COV_MM2
        samples.append(sample)
    return samples


def resident_mb(pid: int, field: str) -> float:
    status = Path(f"/proc/{pid}/status").read_text()
    return int(re.search(rf"^{field}:\s+(\d+) kB", status, re.M).group(1)) / 1024  # type: ignore[union-attr]


def measure(stack: Stack, name: str, path: str, body: dict, repeats: int) -> dict:
    Path(f"/proc/{stack.api_pid}/clear_refs").write_text("5")  # the peak starts again from now
    before_mb = resident_mb(stack.api_pid, "VmRSS")
    seconds, status = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        r = httpx.post(stack.base_url + path, json=body, timeout=600)
        seconds.append(time.perf_counter() - t0)
        status = r.status_code
        if r.status_code >= 300:
            raise SystemExit(f"{name}: {r.status_code} {r.text[:500]}")
    peak_mb = resident_mb(stack.api_pid, "VmHWM") - before_mb
    row = {
        "request": name,
        "status": status,
        "median_s": statistics.median(seconds),
        "min_s": min(seconds),
        "max_s": max(seconds),
        "peak_above_idle_mb": peak_mb,
        "body_mb": len(httpx.Request("POST", "http://x", json=body).content) / 1e6,
    }
    print(
        f"{name:<46} {status}  median {row['median_s']:6.2f} s  (min {row['min_s']:.2f}, "
        f"max {row['max_s']:.2f})  peak +{peak_mb:6.0f} MB  body {row['body_mb']:.1f} MB",
        flush=True,
    )
    return row


def abandoned_stop_s(stack: Stack, samples: list[dict]) -> float | None:
    """Seconds from the client leaving a weighted fit to the API's log line that its work stopped
    (None: the fit finished before the client left)."""
    left = time.time()
    try:
        httpx.post(
            stack.base_url + "/calibrations", json={"samples": samples}, timeout=httpx.Timeout(60, read=0.5)
        )
        return None
    except httpx.ReadTimeout:
        left = time.time()
    log = stack.workdir / "api.log"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        for line in log.read_text(errors="replace").splitlines():
            if "client went away; its work was stopped" in line:
                ts = re.search(r'"ts": "([^"]+)Z"', line).group(1)  # type: ignore[union-attr]
                return datetime.fromisoformat(ts + "+00:00").timestamp() - left
        time.sleep(0.1)
    return None


KEYLESS_BODIES = {
    "invalid UTF-8": b'{"samples": "\xff\xfe"}',
    "malformed JSON": b'{"samples": [',
    "10 MB of JSON": b"[" + b"1," * 5_000_000 + b"1]",
}


def keyless_401_ms(workdir: Path, times: int) -> list[dict]:
    """Each body of KEYLESS_BODIES sent without the key to POST /calibrations and POST /jobs of an
    API that has one: the milliseconds to the 401 (median, max)."""
    workdir.mkdir()
    stack = Stack(workdir, workers=0, env={"HANDEYE_API_KEY": "bench-requests-key"})
    rows = []
    try:
        with httpx.Client(timeout=60) as client:
            for path in ("/calibrations", "/jobs"):
                for name, body in KEYLESS_BODIES.items():
                    ms, statuses = [], set()
                    for _ in range(times):
                        t0 = time.perf_counter()
                        r = client.post(
                            stack.base_url + path, content=body, headers={"content-type": "application/json"}
                        )
                        ms.append((time.perf_counter() - t0) * 1e3)
                        statuses.add(r.status_code)
                    row: dict[str, Any] = {"path": path, "body": name, "statuses": sorted(statuses)}
                    row |= {"median_ms": statistics.median(ms), "max_ms": max(ms)}
                    rows.append(row)
                    print(
                        f"no key, {name:<15} POST {path:<13} {row['statuses']}  median "
                        f"{row['median_ms']:6.1f} ms  max {row['max_ms']:6.1f} ms",
                        flush=True,
                    )
    finally:
        stack.stop()
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--samples", type=int, default=10_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", default="benchmarks/results/requests.json")
    args = parser.parse_args()
    print(f"making {args.samples:,} samples ...", flush=True)
    weighted = cell_samples(args.samples, seed=0, weighted=True)
    plain = [{k: s[k] for k in ("tip_cam_m", "joints_rad")} for s in weighted]
    check = cell_samples(args.samples, seed=1, weighted=True)
    lo, hi = (v.tolist() for v in target_box(JobSpec()))
    with tempfile.TemporaryDirectory(prefix="bench-requests-") as tmp:
        stack = Stack(Path(tmp), workers=0)
        try:
            stored = httpx.post(stack.base_url + "/calibrations", json={"samples": weighted}, timeout=600)
            calibration_id = stored.json()["id"]
            rows = [
                measure(
                    stack,
                    "POST /calibrations (no covariances)",
                    "/calibrations",
                    {"samples": plain},
                    args.repeats,
                ),
                measure(
                    stack,
                    "POST /calibrations (weighted)",
                    "/calibrations",
                    {"samples": weighted},
                    args.repeats,
                ),
                measure(
                    stack,
                    "POST /calibrations/{id}/check (weighted)",
                    f"/calibrations/{calibration_id}/check",
                    {"samples": check},
                    args.repeats,
                ),
                measure(
                    stack,
                    "POST /calibrations/plan (weighted)",
                    "/calibrations/plan",
                    {
                        "samples": weighted,
                        "box_base_m": {"lo": lo, "hi": hi},
                        "home_joints_rad": workspace.home_joints_rad(3).tolist(),
                    },
                    args.repeats,
                ),
            ]
            stop_s = abandoned_stop_s(stack, weighted)
            print(
                f"a client leaving a weighted fit after 0.5 s: its work stopped {stop_s} s later", flush=True
            )
        finally:
            stack.stop()
        keyless = keyless_401_ms(Path(tmp) / "keyed", args.repeats * 10)
    write_result(
        args.out, args, samples=args.samples, requests=rows, abandoned_stop_s=stop_s, keyless_401=keyless
    )


if __name__ == "__main__":
    main()
