"""The OpenAPI says what the server enforces (issue 35, 6; schemathesis ST202 and ST205): for each
value below, the app's own /openapi.json admits it exactly when the server accepts it. These were
schema-valid and refused (an ArmKinematics of two nulls, an empty easy_handeye2 name, an empty
camera position) or refused on the body instead of their field (an empty check), and the schema
listed GET on /calibrations/plan."""

from __future__ import annotations

from typing import Any

import pytest
from jsonschema import Draft202012Validator

from services.robot.arm_calibration import random_deltas
from tests.api.calibration_cells import cell_samples, post, true_camera


@pytest.fixture
def openapi(client) -> dict[str, Any]:
    return client.get("/openapi.json").json()


def admits(openapi: dict[str, Any], schema: dict[str, Any], value: Any) -> bool:
    """Whether ``schema`` (a part of ``openapi``, whose $refs point into its components) admits ``value``."""
    return Draft202012Validator({**schema, "components": openapi["components"]}).is_valid(value)


def query_schema(openapi: dict[str, Any], path: str, name: str) -> dict[str, Any]:
    (parameter,) = [p for p in openapi["paths"][path]["get"]["parameters"] if p["name"] == name]
    return parameter["schema"]


KINEMATICS = [  # (the body's kinematics, accepted)
    ({"deltas": None, "kinematics": None}, False),
    ({}, False),
    ({"deltas": random_deltas(1)}, True),
    ({"deltas": random_deltas(1), "kinematics": None}, True),
]


@pytest.mark.parametrize(("kinematics", "accepted"), KINEMATICS)
def test_arm_kinematics_take_exactly_one_format_in_the_schema_as_on_the_server(
    client, openapi, kinematics, accepted
):
    assert admits(openapi, {"$ref": "#/components/schemas/ArmKinematics"}, kinematics) is accepted
    r = post(client, cell_samples(true_camera(), seed=2, n=12), kinematics=kinematics)
    assert (r.status_code == 201) is accepted, r.text
    if not accepted:
        assert [e["field"] for e in r.json()["detail"]] == ["kinematics"], r.text


@pytest.mark.parametrize(
    ("name", "accepted"),
    [("", False), ("cell_3", True), ("-x", False), ("a" * 255, True), ("a" * 256, False)],
)
def test_an_easy_handeye_name_is_what_the_schema_says(client, openapi, name, accepted):
    schema = query_schema(openapi, "/calibrations/{calibration_id}", "name")
    assert admits(openapi, schema, name) is accepted
    calibration_id = post(client, cell_samples(true_camera(), seed=3, n=12)).json()["id"]
    r = client.get(f"/calibrations/{calibration_id}", params={"format": "easy_handeye", "name": name})
    assert (r.status_code == 200) is accepted, r.text
    if not accepted:
        assert [e["field"] for e in r.json()["detail"]] == ["name"], r.text


@pytest.mark.parametrize("frame", ["", "/base", "ur/base", "1tip"])
def test_a_frame_name_is_what_the_schema_says(client, openapi, frame):
    schema = query_schema(openapi, "/calibrations/{calibration_id}", "robot_base_frame")
    calibration_id = post(client, cell_samples(true_camera(), seed=3, n=12)).json()["id"]
    r = client.get(f"/calibrations/{calibration_id}", params={"format": "ros2", "robot_base_frame": frame})
    assert admits(openapi, schema, frame) is (r.status_code == 200), r.text


@pytest.mark.parametrize(
    ("position", "accepted"),
    [("", False), ("1,2", False), ("a,b,c", False), ("0.1, -0.2,1e-1", True), ("+1.,.5,2", True)],
)
def test_a_camera_position_is_what_the_schema_says(client, openapi, position, accepted):
    """Whether the placement is one the model can use is the server's (a 422 on the quaternion or
    the target's box later): here, only whether the position parses as the schema says."""
    assert admits(openapi, query_schema(openapi, "/predict", "camera_position_m"), position) is accepted
    params = {"model_id": "0" * 32, "target": "0,0,1", "camera_position_m": position}
    r = client.get("/predict", params={**params, "camera_quaternion_wxyz": "1,0,0,0"})
    if accepted:  # parsed: the next refusal is the unknown model's
        assert r.status_code == 404, r.text
    else:
        assert r.status_code == 422 and r.json()["detail"][0]["field"] == "camera_position_m", r.text


def test_an_empty_check_is_refused_by_the_schema_and_on_samples(client, openapi):
    schema = {"$ref": "#/components/schemas/CalibrationCheckIn"}
    assert not admits(openapi, schema, {"samples": [], "camera_noise_mm": 0.5})
    r = client.post(f"/calibrations/{'0' * 32}/check", json={"samples": [], "camera_noise_mm": 0.5})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "samples"], r.text
    assert "at least 1 sample" in r.json()["detail"][0]["msg"]


def test_the_schema_lists_the_methods_each_path_allows(client, openapi):
    """ST205: OPTIONS on a path names the methods the schema declares for it, and only them."""
    ids = {"calibration_id": "0" * 32, "job_id": "0" * 32}  # the route is the path's, found or not
    for path in ("/calibrations", "/calibrations/plan", "/calibrations/{calibration_id}",
                 "/calibrations/{calibration_id}/check", "/jobs", "/jobs/{job_id}"):  # fmt: skip
        declared = ", ".join(sorted(method.upper() for method in openapi["paths"][path]))
        r = client.options(path.format(**ids))
        assert (r.status_code, r.headers["allow"]) == (405, declared), path
