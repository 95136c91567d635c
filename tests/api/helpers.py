"""What the API's tests share: a good job body, a raw POST of JSON text, the check of a 422
that names its field, a TestClient of the app with some settings changed, and a target inside a
model's box as its camera sees it."""

from __future__ import annotations

import numpy as np
from fastapi.testclient import TestClient

from api.main import create_app
from services.task.camera import CameraPose

GOOD = {"dimension": 1, "sim": "kinematic", "budget": {"max_episodes": 1000, "max_seconds": 60}}


def post_raw(client, body: str, **headers):
    """POST /jobs with a literal JSON text (NaN and Infinity are not JSON, but clients send them)."""
    return client.post("/jobs", content=body, headers={"content-type": "application/json", **headers})


def assert_422(response, field: str, *words: str) -> dict:
    assert response.status_code == 422, response.text
    body = response.json()
    errors = {e["field"]: e for e in body["detail"]}
    assert field in errors, body
    text = f"{errors[field]['msg']} {errors[field]['allowed'] or ''}"
    for word in words:
        assert word in text, (word, errors[field])
    assert field in body["message"]
    return errors[field]


def _app(settings, **update):
    """A TestClient of the app with these settings changed (untyped: tests reach ``.app.state``)."""
    return TestClient(create_app(settings.model_copy(update=update)))


def target_in_box(client, model_id: str, fraction: float = 0.4) -> str:
    """A target inside the model's box, as the camera sees it (the ``target`` query of /predict)."""
    m = client.get(f"/models/{model_id}").json()
    lo, hi = np.array(m["target_box_base_m"]["lo"]), np.array(m["target_box_base_m"]["hi"])
    camera = CameraPose.from_quaternion(**m["camera_pose_base"])
    return ",".join(map(str, camera.to_camera(lo + fraction * (hi - lo))))
