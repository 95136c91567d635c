"""End to end over HTTP: uvicorn and real RQ workers as subprocesses, real Redis, SQLite or
PostgreSQL. Slow (a real training run each), so marked ``slow``; they run by default."""

from __future__ import annotations

import io
import json
import os
import signal
import time

import httpx
import numpy as np
import pytest
from mcap.reader import make_reader

from services.learning.ppo import PPOPolicy
from services.robot.kinematics import fk
from services.task.camera import CameraPose
from tests.conftest import SMALL_JOB, TINY_JOB, wait_for_status

pytestmark = pytest.mark.slow


@pytest.fixture(params=["sqlite", "postgresql"])
def database_url(request) -> str:
    return "" if request.param == "sqlite" else request.getfixturevalue("pg_url")


def test_train_register_predict_record(make_service, database_url):
    service = make_service(database_url)
    service.start_api()
    service.start_worker()
    base = service.base_url

    r = httpx.post(f"{base}/jobs", json=SMALL_JOB, headers={"Idempotency-Key": "e2e-1"})
    assert r.status_code == 202, r.text
    job_id = r.json()["id"]
    assert r.headers["Location"] == f"/jobs/{job_id}"
    assert r.json()["status"] == "queued"

    job = wait_for_status(base, job_id, {"succeeded", "failed"}, timeout_s=240)
    assert job["status"] == "succeeded", (job["error"], service.tail("worker0"))
    assert job["progress"]["episodes"] > 0 and job["progress"]["env_steps"] > 0
    # stopped by the rule: its last check of the deterministic policy is in the progress
    assert job["progress"]["validation_success"] >= 0.95, job  # SMALL_JOB stops at 0.95
    assert job["progress"]["validation_sim"] == SMALL_JOB["sim"]  # judged in the job's own sim
    model_id = job["model_id"]

    model = httpx.get(f"{base}/models/{model_id}").json()
    assert model["job_id"] == job_id and model["dimension"] == 1 and model["algorithm"] == "ppo"
    for key in (
        "success_rate",
        "median_error_mm",
        "p95_error_mm",
        "mean_return",
        "return_variance",
        "train_seconds",
        "episodes",
    ):
        assert key in model["metrics"], key
    lo, hi = np.array(model["target_box_base_m"]["lo"]), np.array(model["target_box_base_m"]["hi"])

    # A target 30 % along the box, as the model's camera sees it.
    camera = CameraPose.from_quaternion(**model["camera_pose_base"])
    target_base_m = lo + 0.3 * (hi - lo)
    target_cam_m = camera.to_camera(target_base_m)
    r = httpx.get(
        f"{base}/predict", params={"model_id": model_id, "target": ",".join(map(str, target_cam_m))}
    )
    assert r.status_code == 200, r.text
    answer = r.json()
    assert answer["model_id"] == model_id and len(answer["joint_goals_rad"]) == 6
    np.testing.assert_allclose(answer["target_base_m"], target_base_m, atol=1e-9)
    tip_base_m, _ = fk(answer["joint_goals_rad"])
    assert np.linalg.norm(tip_base_m - target_base_m) <= 0.005, answer
    assert answer["reached"] and answer["final_error_m"] <= 0.005

    batch = httpx.post(
        f"{base}/predict", json={"model_id": model_id, "targets_cam_m": [target_cam_m.tolist()] * 2}
    )
    assert batch.status_code == 200 and len(batch.json()["results"]) == 2

    # A 1-D model is registered without a calibration, and says why; transform mode refuses it.
    calibration = httpx.get(f"{base}/models/{model_id}/calibration").json()
    assert calibration["status"] == "unavailable" and "line" in calibration["reason"], calibration
    assert model["calibration"]["status"] == "unavailable"
    r = httpx.get(
        f"{base}/predict",
        params={"model_id": model_id, "target": ",".join(map(str, target_cam_m)), "mode": "transform"},
    )
    assert r.status_code == 409 and "2-D or 3-D" in r.json()["detail"]

    weights = httpx.get(f"{base}/models/{model_id}/weights")
    assert weights.headers["X-Weights-SHA256"] == model["weights_sha256"]
    assert PPOPolicy.load(io.BytesIO(weights.content)).spec["dimension"] == 1
    curve = httpx.get(f"{base}/models/{model_id}/curve.png")
    assert curve.status_code == 200 and curve.content[:8] == b"\x89PNG\r\n\x1a\n"

    recording = httpx.get(f"{base}/jobs/{job_id}/recording.mcap")
    assert recording.status_code == 200
    reader = make_reader(io.BytesIO(recording.content))
    summary = reader.get_summary()
    assert summary is not None
    schemas = {s.name for s in summary.schemas.values()}
    assert {"foxglove.FrameTransform", "foxglove.SceneUpdate", "handeye.Step"} <= schemas
    steps = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/handeye/step"])]
    assert steps and {"joints_rad", "action", "reward", "ttd_m"} <= steps[0].keys()

    listed = httpx.get(f"{base}/jobs", params={"status": "succeeded"}).json()
    assert [j["id"] for j in listed["items"]] == [job_id]
    health = httpx.get(f"{base}/healthz").json()
    assert health["database"]["ok"] and health["redis"]["ok"]


def test_worker_calibrates_a_2d_model_and_predict_uses_it(make_service, database_url):
    """A 2-D model trained for a few seconds: the policy is poor, but its tips are spread over the
    box and the camera sees each one, so the fit is exact with a noiseless camera."""
    service = make_service(database_url, HANDEYE_CALIBRATION_TARGETS="60", HANDEYE_CALIBRATION_TOUCHES="20")
    service.start_api()
    service.start_worker()
    base = service.base_url
    job_id = httpx.post(f"{base}/jobs", json={**TINY_JOB, "dimension": 2}).json()["id"]
    job = wait_for_status(base, job_id, {"succeeded", "failed"}, timeout_s=120)
    assert job["status"] == "succeeded", (job["error"], service.tail("worker0"))
    model_id = job["model_id"]

    calibration = httpx.get(f"{base}/models/{model_id}/calibration").json()
    assert calibration["status"] == "ok", calibration
    assert calibration["pairs_used"] == 60 and calibration["touches"] == 20  # the settings reached it
    assert calibration["rotation_error_deg"] < 1e-6 and calibration["translation_error_mm"] < 1e-6
    assert calibration["touch_median_error_mm"] < 0.05 and calibration["touches_unreachable"] == 0
    model = httpx.get(f"{base}/models/{model_id}").json()
    assert model["calibration"]["rotation_error_deg"] == calibration["rotation_error_deg"]
    assert '"msg": "calibrated"' in service.logs("worker0")

    lo, hi = np.array(model["target_box_base_m"]["lo"]), np.array(model["target_box_base_m"]["hi"])
    camera = CameraPose.from_quaternion(**model["camera_pose_base"])
    target_base_m = lo + 0.7 * (hi - lo)
    target_cam_m = camera.to_camera(target_base_m)
    r = httpx.get(
        f"{base}/predict",
        params={"model_id": model_id, "target": ",".join(map(str, target_cam_m)), "mode": "transform"},
    )
    assert r.status_code == 200, r.text
    answer = r.json()
    assert answer["mode"] == "transform" and answer["reached"] and answer["final_error_m"] < 1e-4
    tip_base_m, _ = fk(answer["joint_goals_rad"])
    assert np.linalg.norm(tip_base_m - target_base_m) < 1e-3, answer
    batch = httpx.post(
        f"{base}/predict",
        json={"model_id": model_id, "targets_cam_m": [target_cam_m.tolist()], "mode": "transform"},
    )
    assert (
        batch.status_code == 200
        and batch.json()["results"][0]["joint_goals_rad"] == answer["joint_goals_rad"]
    )

    # a job warm-started from this model: the worker reads its weights from the registry
    warm = {**TINY_JOB, "dimension": 2, "warm_start": {"model_id": model_id}}
    warm_id = httpx.post(f"{base}/jobs", json=warm).json()["id"]
    job = wait_for_status(base, warm_id, {"succeeded", "failed"}, timeout_s=120)
    assert job["status"] == "succeeded", (job["error"], service.tail("worker0"))
    warm_model = httpx.get(f"{base}/models/{job['model_id']}").json()
    assert warm_model["metrics"]["warm_started"] is True
    assert warm_model["spec"]["warm_start"] == {"model_id": model_id}


def _wait_running_with_progress(base: str, job_id: str) -> dict:
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        job = httpx.get(f"{base}/jobs/{job_id}").json()
        if job["status"] == "running" and job["progress"]:
            return job
        time.sleep(0.3)
    raise AssertionError(f"job never reported progress: {job}")


LONG_JOB = {**SMALL_JOB, "budget": {"max_episodes": 150_000, "max_seconds": 600, "stop_at_success": None}}


def test_sigkilled_worker_leaves_job_failed_with_reason(make_service):
    service = make_service()
    service.start_api()
    worker = service.start_worker()
    job_id = httpx.post(f"{service.base_url}/jobs", json=LONG_JOB).json()["id"]
    _wait_running_with_progress(service.base_url, job_id)

    os.kill(worker.pid, signal.SIGKILL)
    killed_at = time.monotonic()
    job = wait_for_status(service.base_url, job_id, {"failed", "succeeded", "cancelled"}, timeout_s=120)
    assert job["status"] == "failed"
    assert "heartbeat" in job["error"] and "Resubmit" in job["error"], job["error"]
    assert time.monotonic() - killed_at < 120


def test_sigkilled_worker_job_retried_once_when_spec_asks(make_service):
    service = make_service()
    service.start_api()
    first = service.start_worker()
    job_id = httpx.post(f"{service.base_url}/jobs", json={**LONG_JOB, "retries": 1}).json()["id"]
    _wait_running_with_progress(service.base_url, job_id)
    os.kill(first.pid, signal.SIGKILL)

    job = wait_for_status(service.base_url, job_id, {"queued", "failed"}, timeout_s=60)
    assert job["status"] == "queued" and "queued again" in job["error"], job
    service.start_worker()
    job = _wait_running_with_progress(service.base_url, job_id)
    assert job["attempt"] == 2

    cancelled = httpx.post(f"{service.base_url}/jobs/{job_id}/cancel").json()
    assert cancelled["status"] == "cancelled"
