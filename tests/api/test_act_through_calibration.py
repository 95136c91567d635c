"""``POST /models/{id}/act`` with ``calibration_id``: the tip judged by the camera and by the arm's
joints through a stored calibration (services/calibration/prior.py), through the real app.

A marker camera sees depth ten times worse than across its image; near the calibration's samples
the joints put the tip far better than that. With a calibration, a sighting whose depth noise
alone cannot certify done is done; a sighting the calibration disagrees with (the camera moved)
is judged by the camera alone, and the answer says why."""

from __future__ import annotations

import numpy as np
import pytest

from services.robot import kinematics
from tests.api.calibration_cells import Q_HOME_RAD, cell_samples, field_errors, post, true_camera
from tests.api.test_calibrations import NOMINAL_ARM
from tests.conftest import register_untrained_model

# 1.6 mm along the line of sight on each point: their seen error's margin at 99 % is 5.3 mm, more
# than the model's 5 mm tolerance, so the camera alone can never say done.
COV_MM2 = np.diag([0.05, 0.05, 1.6]) ** 2


@pytest.fixture
def cell(client):
    """A model, a camera only the test knows, and a stored calibration of it (60 samples)."""
    model_id = register_untrained_model(
        client.app.state.sessions, {"dimension": 3, "sim": "kinematic", "tolerance_m": 0.005}
    )
    camera = true_camera()
    samples = cell_samples(camera, seed=7)
    for s in samples:
        s["tip_cov_cam_mm2"] = (np.eye(3) * 0.25).tolist()
    record = post(client, samples, model_id=model_id, kinematics=NOMINAL_ARM).json()
    return model_id, camera, record["id"]


def _step(client, model_id, camera, **extra):
    """One step with the tip on the target (the truth), the target seen where it is and the tip
    one sigma deep, both sent with their depth noise."""
    p_cam_m = camera.to_camera(kinematics.fk(Q_HOME_RAD)[0])
    body = {
        "target_cam_m": p_cam_m.tolist(),
        "tip_cam_m": (p_cam_m + [0.0, 0.0, np.sqrt(COV_MM2[2, 2]) * 1e-3]).tolist(),
        "joints_rad": Q_HOME_RAD.tolist(),
        "prev_action": None,
        "target_cov_cam_mm2": COV_MM2.tolist(),
        "tip_cov_cam_mm2": COV_MM2.tolist(),
        "kinematics": NOMINAL_ARM,
        **extra,
    }
    r = client.post(f"/models/{model_id}/act", json=body)
    assert r.status_code == 200, r.text
    return r.json()


def test_a_tip_the_camera_cannot_certify_is_done_through_the_calibration(client, cell):
    model_id, camera, calibration_id = cell
    alone = _step(client, model_id, camera)
    assert not alone["done"] and "cannot certify done" in alone["noise_warning"]
    assert alone["tip_judged_by"] == "camera" and alone["tip_calibration_d2"] is None
    through = _step(client, model_id, camera, calibration_id=calibration_id)
    assert through["done"] and through["tip_judged_by"] == "camera and calibration"
    assert through["tip_calibration_d2"] < 11.3  # chi-square 3, 99 %
    assert through["done_margin_mm"] < alone["done_margin_mm"]


def test_a_camera_moved_since_its_calibration_is_judged_by_the_camera_alone(client, cell):
    model_id, _, calibration_id = cell
    bumped = true_camera(rotation_deg=(5, -3, 8.5), offset_m=(0.05, 0.01, -0.02))  # 0.5 deg and 1 cm
    answer = _step(client, model_id, bumped, calibration_id=calibration_id)
    assert answer["tip_judged_by"] == "camera" and answer["tip_calibration_d2"] > 100
    assert "has moved since that calibration" in answer["noise_warning"] and not answer["done"]


def test_an_unknown_calibration_is_a_422_on_its_field(client, cell):
    model_id, _, _ = cell
    body = {
        "target_cam_m": [0.0, 0.0, 1.7],
        "tip_cam_m": [0.0, 0.0, 1.7],
        "joints_rad": Q_HOME_RAD.tolist(),
        "prev_action": None,
        "calibration_id": "f" * 32,
    }
    errors = field_errors(client.post(f"/models/{model_id}/act", json=body))
    assert "no calibration with id" in errors["calibration_id"]
