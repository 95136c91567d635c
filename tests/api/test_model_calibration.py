"""The calibration stored with each model: what the worker's step stores (ok, or unavailable with
the reason), ``GET /models/{id}/calibration``, and ``/predict?mode=transform`` through it. In
process, on a real SQLite file and the real Redis; models are registered straight into the
registry with the calibration the worker's own function computes (real calibrate, physics sim)
for an untrained policy: the fit needs the tips spread, not reached. Trained models through the
real worker process are in tests/e2e/test_job_lifecycle.py."""

from __future__ import annotations

import json

import numpy as np
import pytest

from services.registration import calibration_record
from services.robot.kinematics import fk
from services.spec import JobSpec
from services.task.camera import CameraPose
from tests.api.helpers import assert_422
from tests.conftest import TINY_JOB, register_untrained_model, untrained_policy

SPEC_2D = {**TINY_JOB, "dimension": 2}


def record(settings, spec_json: dict, policy=None) -> dict:
    spec = JobSpec.model_validate(spec_json)
    small = settings.model_copy(update={"calibration_targets": 40, "calibration_touches": 10})
    return calibration_record("test-job", policy or untrained_policy(spec), spec, small)


@pytest.fixture
def calibrated(client, settings) -> str:
    """A 2-D model with the calibration the worker stores."""
    return register_untrained_model(client.app.state.sessions, SPEC_2D, record(settings, SPEC_2D))


@pytest.fixture
def one_d(client, settings) -> str:
    """A 1-D model: the worker stores why it has no calibration."""
    return register_untrained_model(client.app.state.sessions, TINY_JOB, record(settings, TINY_JOB))


@pytest.fixture
def uncalibrated(client) -> str:
    """A model with no calibration at all (NULL), as every model registered before migration 0002."""
    return register_untrained_model(client.app.state.sessions, SPEC_2D)


def seen(
    client, model_id: str, fraction: float, shift_base_m=(0.0, 0.0, 0.0)
) -> tuple[np.ndarray, np.ndarray]:
    """(target in the base frame, the same target as the model's camera sees it)."""
    m = client.get(f"/models/{model_id}").json()
    lo, hi = np.array(m["target_box_base_m"]["lo"]), np.array(m["target_box_base_m"]["hi"])
    p_base_m = lo + fraction * (hi - lo) + np.asarray(shift_base_m)
    return p_base_m, CameraPose.from_quaternion(**m["camera_pose_base"]).to_camera(p_base_m)


def csv(p) -> str:
    return ",".join(map(str, p))


# -- what the worker stores ----------------------------------------------------------------------


def test_worker_record_of_a_2d_model_is_the_fit(settings):
    r = record(settings, SPEC_2D)
    assert r["status"] == "ok" and r["pairs_used"] == 40 and r["touches"] == 10
    T = np.array(r["T_base_cam"])
    assert T.shape == (4, 4) and np.allclose(T[3], [0, 0, 0, 1])
    # Noiseless camera: an untrained policy's tips fix T_base_cam exactly.
    assert r["rotation_error_deg"] < 1e-6 and r["translation_error_mm"] < 1e-6
    assert r["touch_median_error_mm"] < 0.05 and r["seconds"] > 0
    assert json.loads(json.dumps(r, allow_nan=False)) == r  # PostgreSQL's json takes it


def test_worker_record_of_a_1d_model_says_why(settings):
    r = record(settings, TINY_JOB)
    assert r == {"status": "unavailable", "reason": r["reason"]}
    for words in ("lie on a line", "2 or 3 dimensions", "train a 2-D or 3-D model"):
        assert words in r["reason"], words


def test_worker_record_of_a_failed_calibration_keeps_the_reason(settings):
    # A real policy of the wrong shape (a 1-D network for a 2-D spec): torch refuses its input.
    broken = untrained_policy(JobSpec.model_validate(TINY_JOB))
    r = record(settings, SPEC_2D, policy=broken)
    assert r["status"] == "unavailable"
    assert r["reason"].startswith("the calibration failed (RuntimeError: ")
    assert "registered without one" in r["reason"] and "test-job" in r["reason"]


# -- GET /models/{id}/calibration ------------------------------------------------------------------


def test_calibration_endpoint_returns_the_fit(client, calibrated):
    r = client.get(f"/models/{calibrated}/calibration")
    assert r.status_code == 200, r.text
    c = r.json()
    assert c["model_id"] == calibrated and c["status"] == "ok"
    for key in (
        "T_base_cam",
        "position_m",
        "quaternion_wxyz",
        "rotation_error_deg",
        "translation_error_mm",
        "residual_rms_mm",
        "residual_max_mm",
        "pairs_used",
        "inliers",
        "touch_median_error_mm",
        "touch_p95_error_mm",
        "touch_max_error_mm",
        "mapping_median_error_mm",
        "touches",
        "touches_unreachable",
        "policy_success_rate",
        "noise_mm",
        "pairing",
        "seed",
        "seconds",
    ):
        assert key in c, key
    T = np.array(c["T_base_cam"])
    camera = CameraPose.from_quaternion(**client.get(f"/models/{calibrated}").json()["camera_pose_base"])
    np.testing.assert_allclose(T, camera.T_base_cam, atol=1e-9)
    np.testing.assert_allclose(c["position_m"], T[:3, 3])
    assert c["seed"] == JobSpec().eval_seed

    summary = client.get(f"/models/{calibrated}").json()["calibration"]
    assert summary["status"] == "ok" and summary["reason"] is None
    assert summary["rotation_error_deg"] == c["rotation_error_deg"]
    assert summary["touch_median_error_mm"] == c["touch_median_error_mm"]
    assert client.get("/models").json()["items"][0]["calibration"] == summary


def test_calibration_of_a_1d_model_is_unavailable_with_the_reason(client, one_d):
    c = client.get(f"/models/{one_d}/calibration").json()
    assert c["status"] == "unavailable" and "line" in c["reason"] and "2-D or 3-D" in c["reason"]
    assert set(c) == {"model_id", "status", "reason"}
    assert client.get(f"/models/{one_d}").json()["calibration"]["status"] == "unavailable"


def test_a_model_without_stored_calibration_says_it_predates_them(client, uncalibrated):
    r = client.get(f"/models/{uncalibrated}/calibration")
    assert r.status_code == 200
    assert r.json()["status"] == "unavailable"
    assert "before calibrations were stored" in r.json()["reason"] and "0002" in r.json()["reason"]
    summary = client.get(f"/models/{uncalibrated}").json()["calibration"]
    assert summary == {
        "status": "unavailable",
        "reason": r.json()["reason"],
        "rotation_error_deg": None,
        "translation_error_mm": None,
        "touch_median_error_mm": None,
    }


def test_calibration_of_an_unknown_or_training_model(client):
    r = client.get("/models/nope/calibration")
    assert r.status_code == 404 and "nope" in r.json()["detail"]
    job_id = client.post("/jobs", json=TINY_JOB).json()["id"]
    r = client.get(f"/models/{job_id}/calibration")
    assert r.status_code == 409 and "still queued" in r.json()["detail"]


def test_openapi_documents_calibration_and_mode(client):
    spec = client.get("/openapi.json").json()
    op = spec["paths"]["/models/{model_id}/calibration"]["get"]
    assert {"200", "404", "409"} <= set(op["responses"])
    one_of = op["responses"]["200"]["content"]["application/json"]["schema"]["oneOf"]
    assert {s["$ref"].rsplit("/", 1)[1] for s in one_of} == {"CalibrationOk", "CalibrationUnavailableOut"}
    (mode,) = [p for p in spec["paths"]["/predict"]["get"]["parameters"] if p["name"] == "mode"]
    assert mode["schema"]["enum"] == ["policy", "transform"] and mode["schema"]["default"] == "policy"
    assert "moved camera" in mode["description"]
    assert "calibration" in spec["components"]["schemas"]["ModelOut"]["properties"]


# -- /predict?mode=transform ----------------------------------------------------------------------


def test_transform_mode_reaches_the_target_through_the_fit(client, calibrated):
    p_base_m, p_cam_m = seen(client, calibrated, 0.3)
    r = client.get("/predict", params={"model_id": calibrated, "target": csv(p_cam_m), "mode": "transform"})
    assert r.status_code == 200, r.text
    a = r.json()
    assert a["mode"] == "transform" and a["steps"] == 1 and a["detail"] is None
    np.testing.assert_allclose(a["target_base_m"], p_base_m, atol=1e-9)
    np.testing.assert_allclose(a["goal_base_m"], p_base_m, atol=1e-6)  # the fit is exact here
    tip_fk_m, _ = fk(a["joint_goals_rad"])
    assert np.linalg.norm(tip_fk_m - p_base_m) < 1e-3
    # The servos settle within 0.05 mm of the goal; the error is against the true target.
    assert np.linalg.norm(np.array(a["tip_base_m"]) - tip_fk_m) < 5e-5
    assert a["reached"] and a["final_error_m"] < 1e-4
    assert a["final_error_m"] == pytest.approx(np.linalg.norm(np.array(a["tip_base_m"]) - p_base_m))


def test_transform_mode_batch(client, calibrated):
    targets = [seen(client, calibrated, f)[1].tolist() for f in (0.1, 0.9)]
    r = client.post("/predict", json={"model_id": calibrated, "targets_cam_m": targets, "mode": "transform"})
    assert r.status_code == 200, r.text
    results = r.json()["results"]
    assert [x["mode"] for x in results] == ["transform"] * 2 and all(x["reached"] for x in results)


def test_policy_mode_is_the_default_and_says_so(client, calibrated):
    _, p_cam_m = seen(client, calibrated, 0.5)
    a = client.get("/predict", params={"model_id": calibrated, "target": csv(p_cam_m)}).json()
    assert a["mode"] == "policy" and a["goal_base_m"] is None
    b = client.post("/predict", json={"model_id": calibrated, "targets_cam_m": [p_cam_m.tolist()]}).json()
    assert b["results"][0]["mode"] == "policy"


def test_transform_mode_with_a_moved_camera_shows_how_far_off_it_puts_the_tip(client, calibrated):
    """The fit is the trained camera's; a placement 3 cm away is the simulator's truth."""
    m = client.get(f"/models/{calibrated}").json()
    trained = CameraPose.from_quaternion(**m["camera_pose_base"])
    moved = CameraPose(trained.position_m + [0.03, 0.0, 0.0], trained.R_base_cam)
    p_base_m, _ = seen(client, calibrated, 0.5)
    r = client.get(
        "/predict",
        params={
            "model_id": calibrated,
            "target": csv(moved.to_camera(p_base_m)),
            "mode": "transform",
            "camera_position_m": csv(moved.position_m),
            "camera_quaternion_wxyz": csv(m["camera_pose_base"]["quaternion_wxyz"]),
        },
    )
    assert r.status_code == 200, r.text
    a = r.json()
    np.testing.assert_allclose(a["target_base_m"], p_base_m, atol=1e-9)
    assert a["final_error_m"] == pytest.approx(0.03, abs=1e-4) and not a["reached"]
    assert "30.00 mm from the target" in a["detail"] and "camera has moved" in a["detail"]


def test_transform_goal_out_of_reach_is_422_with_the_ik_reason(client, calibrated):
    _, far_cam_m = seen(client, calibrated, 0.5, shift_base_m=(-5.0, 0.0, 0.0))
    r = client.get("/predict", params={"model_id": calibrated, "target": csv(far_cam_m), "mode": "transform"})
    assert_422(r, "target", "cannot reach", "out of reach")
    _, near_cam_m = seen(client, calibrated, 0.5)
    targets = [near_cam_m.tolist(), far_cam_m.tolist()]
    body = {"model_id": calibrated, "targets_cam_m": targets, "mode": "transform"}
    assert_422(client.post("/predict", json=body), "targets_cam_m", "targets[1]", "cannot reach")


def test_bad_mode_is_422_listing_the_allowed_values(client, calibrated):
    r = client.get("/predict", params={"model_id": calibrated, "target": "0,0,1", "mode": "ik"})
    assert_422(r, "mode", "'policy'", "'transform'")
    body = {"model_id": calibrated, "targets_cam_m": [[0, 0, 1]], "mode": "ik"}
    err = assert_422(client.post("/predict", json=body), "mode", "'policy'", "'transform'")
    assert err["allowed"] == "mode one of 'policy', 'transform'"


def test_transform_without_a_calibration_is_409_with_the_reason(client, one_d, uncalibrated):
    r = client.get("/predict", params={"model_id": one_d, "target": "0,0,1", "mode": "transform"})
    assert r.status_code == 409
    assert "line" in r.json()["detail"] and "use mode=policy" in r.json()["detail"]
    body = {"model_id": uncalibrated, "targets_cam_m": [[0, 0, 1]], "mode": "transform"}
    r = client.post("/predict", json=body)
    assert r.status_code == 409 and "before calibrations were stored" in r.json()["detail"]


def test_a_stored_calibration_of_an_unreadable_shape_is_unavailable_not_a_500(client):
    model_id = register_untrained_model(
        client.app.state.sessions, SPEC_2D, {"status": "ok", "T_base_cam": "?"}
    )
    r = client.get(f"/models/{model_id}/calibration")
    assert r.status_code == 200, r.text
    assert r.json()["status"] == "unavailable" and "cannot read" in r.json()["reason"]
