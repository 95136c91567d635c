"""``handeye drive`` end to end with real processes: the API (uvicorn) and an RQ worker as
subprocesses, real Redis and SQLite or PostgreSQL, a 2-D model trained through the service, and the client in
its own process driving its simulated cell (its own child process) with a camera placement the
service never sees. Slow (a training run), so marked ``slow``; it runs by default."""

from __future__ import annotations

import json
import subprocess
import sys

import httpx
import pytest

from tests.conftest import REPO, wait_for_status

pytestmark = pytest.mark.slow

# A 2-D job the service trains to >= 0.95 held-out success in about a minute on one core.
DRIVE_JOB = {
    "dimension": 2,
    "sim": "kinematic",
    "budget": {"max_episodes": 100_000, "max_seconds": 150, "stop_at_success": 0.95},
    "eval_episodes": 100,
    "ppo": {"rollout_steps": 1024},
}


@pytest.fixture(params=["sqlite", "postgresql"])
def database_url(request) -> str:
    return "" if request.param == "sqlite" else request.getfixturevalue("pg_url")


def test_drive_reaches_targets_and_calibrates_a_hidden_camera_over_http(make_service, database_url):
    # The worker's own calibration after training is not what is tested here: keep it short.
    service = make_service(database_url, HANDEYE_CALIBRATION_TARGETS="20", HANDEYE_CALIBRATION_TOUCHES="5")
    service.start_api()
    service.start_worker()
    base = service.base_url
    r = httpx.post(f"{base}/jobs", json=DRIVE_JOB)
    assert r.status_code == 202, r.text
    job = wait_for_status(base, r.json()["id"], {"succeeded", "failed"}, timeout_s=300)
    assert job["status"] == "succeeded", (job["error"], service.tail("worker0"))
    model_id = job["model_id"]

    argv = [
        sys.executable,
        "-m",
        "handeye",
        "drive",
        "--api",
        base,
        "--model",
        model_id,
        "--targets",
        "12",
        "--camera-offset-deg",
        "5",
        "--camera-offset-m",
        "0.03",
        "--noise-mm",
        "0.2",
        "--seed",
        "1",
        "--touches",
        "5",
    ]
    done = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, (done.stderr[-4000:], service.tail("api"))
    report = json.loads(done.stdout.strip().splitlines()[-1])

    assert report["model_id"] == model_id and report["targets"] == 12 and len(report["episodes"]) == 12
    assert any(abs(a) > 0.1 for a in report["camera_rotation_deg"])  # the camera was moved, and hidden
    assert report["reached_fraction"] >= 0.75, report["episodes"]
    assert report["max_steps"] == 16
    assert report["done_but_missed"] == 0  # done means within the tolerance, by the cell's truth
    assert report["act_calls"] > 12 and report["act_latency_ms_p50"] > 0

    assert isinstance(report["calibration_id"], str), report["calibration_error"]
    assert report["n_samples"] == report["samples_sent"] > 12 and report["n_inliers"] >= 12
    assert report["rotation_error_deg"] < 0.2 and report["translation_error_mm"] < 10, report
    assert report["rotation_sigma_deg"] > 0 and report["translation_sigma_mm"] > 0
    assert report["touches"] == 5 and report["touch_median_error_mm"] < 3, report

    assert "target 12/12" in done.stderr  # the per-target lines and the bar go to stderr
