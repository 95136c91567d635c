"""``/jobs`` and every bad-input case, through FastAPI's TestClient on a real SQLite file and the
real Redis (a queue of the test's own): job specs refused with the field named, submission,
idempotency, listing, cancelling, unknown ids, the API key on mutations, ``/healthz`` and the
OpenAPI. No worker runs here: jobs stay queued unless a test registers a model directly in the
registry."""

from __future__ import annotations

import pytest

from services.registry.migrate import head_revision
from services.spec import JobSpec
from services.task.env import target_box
from tests.api.helpers import GOOD, assert_422, post_raw
from tests.conftest import register_untrained_model

# -- bad job specs -----------------------------------------------------------------------------


@pytest.mark.parametrize("dimension", [0, 4, -1])
def test_dimension_outside_1_to_3(client, dimension):
    err = assert_422(client.post("/jobs", json={**GOOD, "dimension": dimension}), "dimension")
    assert err["allowed"] == "1 <= dimension <= 3"


@pytest.mark.parametrize("q", [[0, 0, 0, 0], [1, 1, 0, 0], [0.5, 0.5, 0.5, 0.4]])
def test_zero_or_non_unit_quaternion(client, q):
    r = client.post("/jobs", json={**GOOD, "camera": {"quaternion_wxyz": q}})
    assert_422(r, "camera.quaternion_wxyz", "unit quaternion", "norm")


@pytest.mark.parametrize(
    "body, field",
    [
        ('{"tolerance_m": NaN}', "tolerance_m"),
        ('{"camera": {"position_m": [0, Infinity, 0]}}', "camera.position_m.1"),
        ('{"budget": {"max_seconds": -Infinity}}', "budget.max_seconds"),
        ('{"shaping": {"reward_gains": [10, 20, NaN, 80]}}', "shaping.reward_gains.2"),
        ('{"camera": {"quaternion_wxyz": [NaN, 0, 0, 0]}}', "camera.quaternion_wxyz.0"),
    ],
)
def test_nan_and_inf_anywhere(client, body, field):
    assert_422(post_raw(client, body), field, "finite")
    # An integer field says what it wants: an integer (NaN is a float).
    assert_422(post_raw(client, '{"dimension": NaN}'), "dimension", "valid integer")


@pytest.mark.parametrize(
    "shaping, field, words",
    [
        ({"reward_gains": [10, 20, 15, 80]}, "shaping.reward_gains", ("DASS rule", "must not fall")),
        (
            {"action_gains_m": [0.1, 0.05, 0.06, 0.01]},
            "shaping.action_gains_m",
            ("DASS rule", "must not grow"),
        ),
        ({"thresholds_m": [0.1, 0.2, 0.05]}, "shaping.thresholds_m", ("strictly decreasing",)),
        ({"thresholds_m": [0.1, 0.05, -0.01]}, "shaping.thresholds_m", ("positive",)),
    ],
)
def test_dass_rule_broken(client, shaping, field, words):
    assert_422(client.post("/jobs", json={**GOOD, "shaping": shaping}), field, *words)


@pytest.mark.parametrize(
    "budget, field, words",
    [
        ({"max_episodes": -5}, "budget.max_episodes", ("greater than or equal to 1", "1 <= max_episodes")),
        ({"max_episodes": 0}, "budget.max_episodes", ("1 <= max_episodes",)),
        ({"max_seconds": -1}, "budget.max_seconds", ("greater than 0", "0 < max_seconds")),
        ({"max_episodes": 300_000}, "budget.max_episodes", ("200,000", "HANDEYE_MAX_EPISODES")),
        ({"max_seconds": 7200}, "budget.max_seconds", ("3600", "HANDEYE_MAX_SECONDS")),
    ],
)
def test_negative_or_over_limit_budget(client, budget, field, words):
    assert_422(client.post("/jobs", json={**GOOD, "budget": budget}), field, *words)


def test_unknown_algorithm_and_shaping(client):
    r = client.post("/jobs", json={**GOOD, "algorithm": "td3", "shaping": {"reward": "exponential"}})
    assert_422(r, "algorithm", "'ppo'")
    assert_422(r, "shaping.reward", "'static'", "'adaptive'", "'dass'")


def test_unknown_field_and_bad_json_are_422_not_500(client):
    assert_422(client.post("/jobs", json={**GOOD, "gamma": 0.9}), "gamma", "Extra inputs")
    r = post_raw(client, '{"dimension": 1,')
    assert r.status_code == 422 and r.json()["detail"][0]["type"] == "json_invalid"
    assert post_raw(client, "[1, 2]").status_code == 422


@pytest.mark.parametrize(
    "body",
    [
        "null",
        '"x"',
        '{"ppo": {"n_envs": 1e9}}',
        '{"seed": 1.5}',
        '{"target_box_m": {"lo": [1,1,1], "hi": [0,0,0]}}',
        '{"max_steps": "lots"}',
        '{"camera": {"position_m": [100, 0, 0]}}',
        '{"retries": 2}',
    ],
)
def test_more_bad_bodies_never_500(client, body):
    r = post_raw(client, body)
    assert r.status_code == 422, r.text
    assert all(e["field"] and e["msg"] for e in r.json()["detail"])


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ('{"dimension": true}', "dimension"),
        ('{"dimension": "1"}', "dimension"),
        ('{"seed": 1.5}', "seed"),
        ('{"ppo": {"epochs": "4"}}', "ppo.epochs"),
        ('{"camera": {"position_m": [true, 0, 1]}}', "camera.position_m.0"),
        ('{"budget": {"max_seconds": "60"}}', "budget.max_seconds"),
    ],
)
def test_a_number_is_a_number_not_a_boolean_or_a_string(client, body, field):
    """Issue 24, 7: {"dimension": true} and {"dimension": "1"} were accepted and trained dimension 1."""
    r = post_raw(client, body)
    assert r.status_code == 422, r.text
    assert [e["field"] for e in r.json()["detail"]] == [field]
    assert client.app.state.queue.count == 0
    assert post_raw(client, '{"dimension": 1, "sim": "kinematic", "tolerance_m": 0}').status_code == 422
    ok = client.post(
        "/jobs", json={**GOOD, "tolerance_m": 0.005, "budget": {"max_episodes": 10, "max_seconds": 60}}
    )
    assert ok.status_code == 202, ok.text


def test_a_service_limit_names_its_configured_bound_and_the_number_as_sent(client):
    """Issue 24, 9: the message printed 'got 1.04858e+06' beside the spec's bound, not the service's."""
    r = client.post("/jobs", json={"dimension": 1, "budget": {"max_episodes": 1 << 20}})
    [error] = r.json()["detail"]
    assert error["field"] == "budget.max_episodes" and "got 1,048,576" in error["msg"], error
    assert error["allowed"] == "max_episodes <= 200,000 (HANDEYE_MAX_EPISODES)", error


def test_a_target_box_the_arm_cannot_reach_is_a_422_naming_the_corner(client):
    """Issue "Hardening", D3: such a box was accepted and failed in the worker."""
    far = {**GOOD, "target_box_m": {"lo": [10, 10, 10], "hi": [10.2, 10, 10]}}
    error = assert_422(client.post("/jobs", json=far), "target_box_m", "cannot reach this target box")
    assert "its centre [10.1, 10.0, 10.0] m" in error["msg"] and "out of reach" in error["msg"], error
    lo, hi = target_box(JobSpec(dimension=2))
    half_out = {**GOOD, "target_box_m": {"lo": lo.tolist(), "hi": (hi + [0.0, 0.0, 1.5]).tolist()}}
    assert_422(client.post("/jobs", json=half_out), "target_box_m", "its corner")
    assert client.app.state.queue.count == 0
    inside = {**GOOD, "target_box_m": {"lo": lo.tolist(), "hi": hi.tolist()}}
    assert client.post("/jobs", json=inside).status_code == 202


def test_a_paper_box_the_arm_cannot_work_is_a_422_naming_the_arm_and_the_corner(client):
    error = assert_422(
        client.post("/jobs", json={**GOOD, "robot": "ur3", "dimension": 3}), "robot", "UR3 cannot"
    )
    assert (
        "the paper's 3-D box" in error["msg"]
        and "its corner" in error["msg"]
        and "0.5 m reach" in error["msg"]
    )
    assert client.post("/jobs", json={**GOOD, "robot": "ur3", "dimension": 2}).status_code == 202
    assert_422(client.post("/jobs", json={**GOOD, "robot": "ur11"}), "robot", "ur10e")


def test_a_model_records_its_arm(client):
    model_id = register_untrained_model(client.app.state.sessions, {"robot": "ur10e", "eval_episodes": 10})
    model = client.get(f"/models/{model_id}").json()
    assert model["spec"]["robot"] == "ur10e" and model["robot"] == "ur10e"
    assert model["dh"]["d_m"][0] == 0.1807 and model["kinematics"] == "nominal DH"


def test_a_405_names_every_method_the_path_serves(client):
    """Issue "Hardening", D4: OPTIONS /jobs answered allow: POST although GET is served too."""
    r = client.options("/jobs")
    assert r.status_code == 405 and r.headers["allow"] == "GET, POST", r.headers
    r = client.delete("/models/" + "0" * 32)
    assert r.status_code == 405 and r.headers["allow"] == "GET"
    assert r.json() == {"detail": "Method Not Allowed"}


# -- jobs --------------------------------------------------------------------------------------


def test_submit_returns_202_location_and_queues(client, settings):
    r = client.post("/jobs", json=GOOD)
    assert r.status_code == 202
    job_id = r.json()["id"]
    assert r.json() == {"id": job_id, "status": "queued"}
    assert r.headers["location"] == f"/jobs/{job_id}"
    assert len(job_id) == 32 and int(job_id, 16) >= 0
    job = client.get(f"/jobs/{job_id}").json()
    assert job["status"] == "queued" and job["model_id"] is None and job["error"] is None
    assert job["spec"] == JobSpec.model_validate(GOOD).model_dump(mode="json")
    assert client.app.state.queue.count == 1


def test_idempotency_key(client):
    first = client.post("/jobs", json=GOOD, headers={"Idempotency-Key": "k-1"})
    again = client.post("/jobs", json=GOOD, headers={"Idempotency-Key": "k-1"})
    assert first.status_code == again.status_code == 202
    assert first.json()["id"] == again.json()["id"]
    assert again.headers["location"] == first.headers["location"]
    other = client.post("/jobs", json={**GOOD, "seed": 7}, headers={"Idempotency-Key": "k-1"})
    assert_422(other, "idempotency-key", "different body")
    assert (
        client.post("/jobs", json=GOOD, headers={"Idempotency-Key": "k-2"}).json()["id"] != first.json()["id"]
    )
    assert client.get("/jobs").json()["total"] == 2


def test_list_filter_and_paginate(client):
    ids = [client.post("/jobs", json={**GOOD, "seed": i}).json()["id"] for i in range(5)]
    client.post(f"/jobs/{ids[0]}/cancel")
    page = client.get("/jobs", params={"limit": 2, "offset": 0}).json()
    assert page["total"] == 5 and len(page["items"]) == 2
    rest = client.get("/jobs", params={"limit": 10, "offset": 2}).json()["items"]
    assert len(rest) == 3
    assert {j["id"] for j in page["items"] + rest} == set(ids)
    cancelled = client.get("/jobs", params={"status": "cancelled"}).json()
    assert [j["id"] for j in cancelled["items"]] == [ids[0]]
    assert client.get("/jobs", params={"status": "bogus"}).status_code == 422
    assert client.get("/jobs", params={"limit": 0}).status_code == 422


def test_cancel_queued_then_cancel_again_is_409(client):
    job_id = client.post("/jobs", json=GOOD).json()["id"]
    r = client.post(f"/jobs/{job_id}/cancel")
    assert r.status_code == 200 and r.json()["status"] == "cancelled"
    assert client.post(f"/jobs/{job_id}/cancel").status_code == 409


@pytest.mark.parametrize(
    "method, path",
    [
        ("get", "/jobs/nope"),
        ("post", "/jobs/nope/cancel"),
        ("get", "/jobs/nope/recording.mcap"),
        ("get", "/models/nope"),
        ("get", "/models/nope/weights"),
        ("get", "/models/nope/curve.png"),
        ("get", "/models/nope/calibration"),
        ("get", "/predict?model_id=nope&target=0,0,0"),
        ("get", "/predict?model_id=nope&target=0,0,0&mode=transform"),
    ],
)
def test_unknown_ids_are_404(client, method, path):
    r = getattr(client, method)(path)
    assert r.status_code == 404 and "nope" in r.json()["detail"]


def test_predict_on_a_model_still_training_is_409(client):
    job_id = client.post("/jobs", json=GOOD).json()["id"]
    r = client.get("/predict", params={"model_id": job_id, "target": "0,0,0"})
    assert r.status_code == 409 and "still queued" in r.json()["detail"]
    assert client.get(f"/models/{job_id}").status_code == 409
    assert client.get(f"/jobs/{job_id}/recording.mcap").status_code == 409


def test_api_key_guards_mutations(settings):
    from fastapi.testclient import TestClient

    from api.main import create_app

    with TestClient(create_app(settings.model_copy(update={"api_key": "s3cret"}))) as c:
        assert c.post("/jobs", json=GOOD).status_code == 401
        assert c.post("/jobs", json=GOOD, headers={"X-API-Key": "wrong"}).status_code == 401
        r = c.post("/jobs", json=GOOD, headers={"X-API-Key": "s3cret"})
        assert r.status_code == 202
        assert c.get(f"/jobs/{r.json()['id']}").status_code == 200  # reads stay open
        assert c.post(f"/jobs/{r.json()['id']}/cancel").status_code == 401


def test_healthz_reports_database_and_redis(client, settings):
    h = client.get("/healthz")
    assert h.status_code == 200
    assert h.json()["database"]["ok"] and h.json()["redis"]["ok"]
    assert f"revision {head_revision()}" in h.json()["database"]["detail"]


def test_healthz_503_when_redis_is_down(settings):
    from fastapi.testclient import TestClient

    from api.main import create_app

    with TestClient(create_app(settings.model_copy(update={"redis_url": "redis://127.0.0.1:1/0"}))) as c:
        h = c.get("/healthz")
        assert h.status_code == 503
        assert h.json()["database"]["ok"] and not h.json()["redis"]["ok"]
        r = c.post("/jobs", json=GOOD)
        assert r.status_code == 503 and "Redis" in r.json()["detail"]
        assert int(r.headers["Retry-After"]) > 0
        assert c.get("/jobs").json()["total"] == 0  # refused whole: no failed job left behind


def test_openapi_docs(client):
    assert client.get("/docs").status_code == 200
    paths = client.get("/openapi.json").json()["paths"]
    for path in (
        "/jobs",
        "/jobs/{job_id}",
        "/jobs/{job_id}/cancel",
        "/jobs/{job_id}/recording.mcap",
        "/models",
        "/models/{model_id}",
        "/models/{model_id}/weights",
        "/models/{model_id}/curve.png",
        "/models/{model_id}/calibration",
        "/predict",
        "/healthz",
    ):
        assert path in paths, path
