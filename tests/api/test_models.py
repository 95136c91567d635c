"""The serving routes on a registered model (an untrained policy, registered straight into the
registry: no training run): /models, /predict, the weights, their checks."""

from __future__ import annotations

import io
import json
import math

import numpy as np
import pytest
import torch
from sqlalchemy import update

from services.learning.ppo import ActorCritic, PPOPolicy
from services.registry import jobs
from services.registry.tables import Model
from services.spec import JobSpec
from services.task.env import model_geometry
from tests.api.helpers import GOOD, assert_422, post_raw

# -- a registered model (an untrained policy, registered straight into the registry) ------------


@pytest.fixture
def model_id(client) -> str:
    spec = JobSpec.model_validate(GOOD)
    torch.manual_seed(0)
    policy = PPOPolicy(ActorCritic(4, 1), spec.model_dump(mode="json"))
    weights = io.BytesIO()
    policy.save(weights)
    curve = {
        "window": 20,
        "episode": [20, 40],
        "success_rate": [0.1, 0.2],
        "success_rate_smoothed": [0.1, 0.15],
        "mean_return": [1.0, 2.0],
        "mean_return_smoothed": [1.0, 1.5],
    }
    metrics = {
        "success_rate": 0.0,
        "median_error_mm": 50.0,
        "p95_error_mm": 90.0,
        "mean_return": 1.5,
        "return_variance": 0.25,
        "train_seconds": 1.0,
        "episodes": 40,
    }
    with client.app.state.sessions() as session:
        job = jobs.create_job(session, spec.model_dump(mode="json"), None, 1)
        session.commit()
        attempt = jobs.claim(session, job.id, "test")
        assert attempt is not None
        mid = jobs.succeed(
            session,
            job.id,
            attempt,
            jobs.Registration(
                algorithm="ppo",
                dimension=1,
                spec=spec.model_dump(mode="json"),
                metrics=metrics,
                curve=curve,
                geometry=model_geometry(spec),
                weights=weights.getvalue(),
                artifacts={"curve.png": ("image/png", b"\x89PNG fake")},
                progress={"episodes": 40},
            ),
        )
        session.commit()
    assert mid is not None
    return mid


def _target(client, model_id: str, fraction: float) -> str:
    m = client.get(f"/models/{model_id}").json()
    lo, hi = np.array(m["target_box_base_m"]["lo"]), np.array(m["target_box_base_m"]["hi"])
    from services.task.camera import CameraPose

    cam = CameraPose.from_quaternion(**m["camera_pose_base"])
    return ",".join(map(str, cam.to_camera(lo + fraction * (hi - lo))))


def test_model_has_the_contract_fields(client, model_id):
    m = client.get(f"/models/{model_id}").json()
    for key in (
        "id",
        "job_id",
        "algorithm",
        "dimension",
        "spec",
        "metrics",
        "camera_pose_base",
        "target_box_base_m",
        "tool_offset_m",
        "weights_sha256",
        "created_at",
        "base_pose_world",
    ):
        assert key in m, key
    assert set(m["camera_pose_base"]) == {"position_m", "quaternion_wxyz"}
    assert set(m["target_box_base_m"]) == {"lo", "hi"}
    assert m["tool_offset_m"] == [0.0, 0.0, 0.15]
    assert client.get(f"/jobs/{m['job_id']}").json()["model_id"] == model_id
    assert client.get("/models").json()["items"][0]["id"] == model_id


def test_predict_answers_the_contract(client, model_id):
    r = client.get("/predict", params={"model_id": model_id, "target": _target(client, model_id, 0.3)})
    assert r.status_code == 200, r.text
    a = r.json()
    for key in (
        "model_id",
        "joint_goals_rad",
        "tip_base_m",
        "target_base_m",
        "steps",
        "reached",
        "final_error_m",
    ):
        assert key in a
    assert len(a["joint_goals_rad"]) == 6 and all(math.isfinite(q) for q in a["joint_goals_rad"])
    assert a["reached"] or "mm from the target" in a["detail"]  # an untrained policy usually misses


def test_predict_target_out_of_reach_is_422_with_reason(client, model_id):
    r = client.get("/predict", params={"model_id": model_id, "target": _target(client, model_id, 3.0)})
    assert_422(r, "target", "outside the model's target box", "trained for")
    body = {"model_id": model_id, "targets_cam_m": [[0, 0, 0], [5, 5, 5]]}
    assert_422(client.post("/predict", json=body), "targets_cam_m", "targets[0]")


@pytest.mark.parametrize(
    "params, field",
    [
        ({"target": "1,2"}, "target"),
        ({"target": "1,2,nan"}, "target"),
        ({"target": "a,b,c"}, "target"),
        ({"target": "0,0,inf"}, "target"),
        ({"camera_position_m": "0,0,1"}, "camera_quaternion_wxyz"),
        ({"camera_position_m": "0,0,1", "camera_quaternion_wxyz": "0,0,0,0"}, "camera_quaternion_wxyz"),
        ({"camera_position_m": "0,nan,1", "camera_quaternion_wxyz": "1,0,0,0"}, "camera_position_m"),
    ],
)
def test_predict_bad_query_is_422(client, model_id, params, field):
    params = {"model_id": model_id, "target": "0,0,0", **params}
    assert_422(client.get("/predict", params=params), field)


@pytest.mark.parametrize(
    ("target", "words"),
    [
        ("0,0,1e300", ("each within +-100 m", "'0,0,1e300' has 1e+300")),
        ("0,0,1e999", ("finite", "has one beyond ±1.798e+308")),  # the pattern's, but beyond a float
        ("0,-1e999,0", ("finite", "'0,-1e999,0' has one beyond ±1.798e+308")),  # not "over": -inf
        ("1_000,0,1", ("expected 3 finite numbers",)),  # float() reads it; the schema's pattern not
        ("9" * 10_000, ("'" + "9" * 64 + "'... (10,000 characters)",)),
    ],
)
def test_a_target_is_refused_naming_what_it_takes_and_quoting_it_cut(client, model_id, target, words):
    """Issue 35, 6: the refused text was echoed whole (10 kB back for 10 kB sent) and a target at
    1e300 m reached the box check, whose message printed 300 digits."""
    r = client.get("/predict", params={"model_id": model_id, "target": target})
    error = assert_422(r, "target", *words)
    assert len(error["msg"]) < 250, error


def test_predict_batch_bad_body_is_422(client, model_id):
    assert_422(client.post("/predict", json={"model_id": model_id, "targets_cam_m": []}), "targets_cam_m")
    body = f'{{"model_id": "{model_id}", "targets_cam_m": [[0, NaN, 0]]}}'
    r = client.post("/predict", content=body, headers={"content-type": "application/json"})
    assert_422(r, "targets_cam_m.0.1", "finite")
    moved = {
        "model_id": model_id,
        "targets_cam_m": [[0, 0, 0]],
        "camera": {"position_m": [0, 0, 0], "quaternion_wxyz": [2, 0, 0, 0]},
    }
    assert_422(client.post("/predict", json=moved), "camera.quaternion_wxyz", "unit quaternion")


def test_predict_with_a_moved_camera(client, model_id):
    """The same base-frame target seen from a moved camera gives the same base target."""
    m = client.get(f"/models/{model_id}").json()
    from services.task.camera import CameraPose, look_at, quaternion_from_R

    lo, hi = np.array(m["target_box_base_m"]["lo"]), np.array(m["target_box_base_m"]["hi"])
    p_base = lo + 0.6 * (hi - lo)
    eye = np.array([1.0, -1.5, 1.2])
    q = quaternion_from_R(look_at(eye, p_base))
    cam = CameraPose.from_quaternion(eye, q)
    r = client.get(
        "/predict",
        params={
            "model_id": model_id,
            "target": ",".join(map(str, cam.to_camera(p_base))),
            "camera_position_m": ",".join(map(str, eye)),
            "camera_quaternion_wxyz": ",".join(map(str, q)),
        },
    )
    assert r.status_code == 200, r.text
    np.testing.assert_allclose(r.json()["target_base_m"], p_base, atol=1e-9)


def test_weights_and_curve_downloads(client, model_id):
    m = client.get(f"/models/{model_id}").json()
    w = client.get(f"/models/{model_id}/weights")
    assert w.status_code == 200 and w.headers["x-weights-sha256"] == m["weights_sha256"]
    assert PPOPolicy.load(io.BytesIO(w.content)).spec["dimension"] == 1
    assert client.get(f"/models/{model_id}/curve.png").headers["content-type"] == "image/png"


def test_tampered_weights_are_refused_with_a_reason(client, model_id):
    with client.app.state.sessions() as session:
        session.execute(update(Model).where(Model.id == model_id).values(weights=b"not the weights"))
        session.commit()
    r = client.get(f"/models/{model_id}/weights")
    assert r.status_code == 500 and "sha256" in r.json()["detail"] and "refusing" in r.json()["detail"]
    r = client.get("/predict", params={"model_id": model_id, "target": "0,0,0"})
    assert r.status_code == 500 and "sha256" in r.json()["detail"]


def test_422_body_is_plain_json(client):
    body = post_raw(client, '{"tolerance_m": NaN, "dimension": 9}').json()
    assert json.loads(json.dumps(body, allow_nan=False)) == body
    assert {e["field"] for e in body["detail"]} == {"tolerance_m", "dimension"}


def test_a_trailing_slash_redirect_stays_on_this_server(client):
    """Issue 24, 9: the 307 built its Location from the Host header, which the client sets."""
    r = client.get("/jobs/?limit=1", headers={"Host": "evil.example"}, follow_redirects=False)
    assert r.status_code == 307 and r.headers["location"] == "/jobs?limit=1", r.headers
    assert client.get("/jobs/", follow_redirects=True).status_code == 200
