"""Calibration from samples a client collected (``/calibrations``), end to end through the real app
on real SQLite (one test on PostgreSQL) and Redis: a synthetic cell whose true camera only the test
knows, the fit and its bootstrap sigmas against that truth, outliers, every refusal, the registry
migration from revision 0002 with data, the ROS exports, and ``/predict`` through a stored
calibration."""

from __future__ import annotations

import json
from datetime import datetime

import numpy as np
import yaml
from fastapi.testclient import TestClient

from api.main import create_app
from services.calibration.fit import pose_errors
from services.robot import kinematics, workspace
from services.robot.arm_calibration import perturbed_arm, random_deltas
from services.robot.arms import UR10
from services.spec import JobSpec
from services.task.camera import quaternion_from_R
from services.task.env import target_box
from tests.api.calibration_cells import (
    BOX_HI_M,
    BOX_LO_M,
    NOISE_M,
    Q_HOME_RAD,
    T_of,
    cell_samples,
    field_errors,
    post,
    true_camera,
)
from tests.conftest import register_untrained_model

KEY = "calibration key"


# -- the fit and its uncertainty ---------------------------------------------------------------


# The simulated arm is exactly the nominal UR10: saying so (zero deltas) leaves the sigmas to the
# sightings alone; without it the fit allows for a real arm's kinematic error (tested below).
NOMINAL_ARM = {"deltas": {k: [0.0] * 6 for k in ("delta_theta", "delta_a", "delta_d", "delta_alpha")}}


def test_a_cell_is_fitted_within_its_sigmas_and_stored(client):
    camera = true_camera()
    samples = cell_samples(camera, seed=1)
    r = post(client, samples, kinematics=NOMINAL_ARM)
    assert r.status_code == 201, r.text
    record = r.json()
    assert r.headers["location"] == f"/calibrations/{record['id']}"
    rotation_error_deg, translation_error_mm = pose_errors(T_of(record), camera.T_base_cam)
    assert rotation_error_deg < 0.1 and translation_error_mm < 2.0, (rotation_error_deg, translation_error_mm)
    assert np.allclose(record["position_m"], T_of(record)[:3, 3])
    assert np.allclose(record["quaternion_wxyz"], quaternion_from_R(T_of(record)[:3, :3]))
    assert record["n_samples"] == 60 and record["n_inliers"] >= 58 and len(record["inlier_mask"]) == 60
    # Residuals are the 3-D noise: RMS sqrt(3) x 0.5 mm, less what the six fitted parameters absorb.
    assert 0.6 < record["residual_rms_mm"] < 1.1
    # Sigmas: positive, the size of the true error, and covering it.
    assert record["sigma_method"] == "bootstrap" and record["bootstrap_resamples"] == 200
    assert 0.005 < record["rotation_sigma_deg"] < 0.1 and 0.1 < record["translation_sigma_mm"] < 3.0
    assert rotation_error_deg <= 3 * record["rotation_sigma_deg"]
    assert translation_error_mm <= 3 * record["translation_sigma_mm"]
    assert record["model_id"] is None and record["tool_offset_m"] == [0.0, 0.0, 0.15]
    assert record["samples"] == samples  # kept, to repeat the fit
    assert record["robot"] == "ur10" and record["kinematics"]["deltas"] == NOMINAL_ARM["deltas"]
    assert record["kinematic_rotation_sigma_deg"] == 0 and record["kinematic_translation_sigma_mm"] == 0

    # Stored as answered; the same samples fit again to the same numbers (seeded).
    stored = client.get(f"/calibrations/{record['id']}").json()
    assert stored == record
    again = post(client, samples, kinematics=NOMINAL_ARM).json()
    assert again["id"] != record["id"]
    assert {k: again[k] for k in ("T_base_cam", "rotation_sigma_deg", "translation_sigma_mm")} == {
        k: record[k] for k in ("T_base_cam", "rotation_sigma_deg", "translation_sigma_mm")
    }


def test_without_the_arms_kinematics_the_sigmas_allow_for_its_error(client):
    samples = cell_samples(true_camera(), seed=1)
    known = post(client, samples, kinematics=NOMINAL_ARM).json()
    record = post(client, samples).json()
    np.testing.assert_allclose(record["T_base_cam"], known["T_base_cam"], atol=1e-9)  # the same tips
    assert record["sigma_method"] == "bootstrap+arm" and record["kinematics"] is None
    # The allowance for an arm off its DH by up to 2 mm / 0.05 deg, in quadrature with the bootstrap.
    rotation_deg, translation_mm = (
        record["kinematic_rotation_sigma_deg"],
        record["kinematic_translation_sigma_mm"],
    )
    assert 0.01 < rotation_deg < 0.5 and 0.5 < translation_mm < 10
    assert np.isclose(record["rotation_sigma_deg"], np.hypot(known["rotation_sigma_deg"], rotation_deg))
    assert np.isclose(record["translation_sigma_mm"], np.hypot(known["translation_sigma_mm"], translation_mm))


def test_an_arm_off_its_dh_is_covered_by_the_allowance_and_fitted_with_its_kinematics(client):
    """10 cells whose arms are off their nominal DH (each a and d up to 2 mm, each joint zero up
    to 0.05 deg) and cameras within 10 deg / 10 cm of the default, 120 samples each at 0.5 mm:
    without the kinematics 3 sigma covers the true error in at least 9 (the allowance); with them
    the fit is within 0.1 deg of the truth and 1 mm at the median (the camera 2 m away turns the
    sightings' noise into about that; benchmarks/bench_arms.py measures the floor's cells)."""
    covered, without, known = 0, [], []
    for seed in range(10):
        rng = np.random.default_rng([seed, 77])
        camera = true_camera(rng.uniform(-10, 10, 3), rng.uniform(-0.1, 0.1, 3))
        samples = cell_samples(camera, seed=200 + seed, n=120, arm=perturbed_arm(UR10, 300 + seed))
        record = post(client, samples).json()
        errors = pose_errors(T_of(record), camera.T_base_cam)
        without.append(errors)
        covered += (
            errors[0] <= 3 * record["rotation_sigma_deg"] and errors[1] <= 3 * record["translation_sigma_mm"]
        )
        fitted = post(client, samples, kinematics={"deltas": random_deltas(300 + seed)}).json()
        known.append(pose_errors(T_of(fitted), camera.T_base_cam))
    assert covered >= 9, (covered, without)
    assert max(r for r, _ in known) < 0.1 and np.median([t for _, t in known]) < 1.0, known
    # Without them the error is the arm's, several times the sightings' (docs/robot.md).
    assert np.median([t for _, t in without]) > 3 * np.median([t for _, t in known])


def test_without_a_model_the_arm_is_the_requests_and_bad_kinematics_are_named(client):
    r = post(client, cell_samples(true_camera(), seed=1), robot="ur10e")
    assert r.status_code == 201 and r.json()["robot"] == "ur10e"
    errors = field_errors(post(client, cell_samples(true_camera(), seed=1), kinematics={"x": 1}))
    assert list(errors) == ["kinematics.x"]


def test_outliers_are_left_out_of_the_fit(client):
    camera = true_camera()
    samples = cell_samples(camera, seed=2)
    rng = np.random.default_rng(3)
    wrong = [4, 17, 30, 51]
    for i in wrong:  # a sighting of something else: 2-5 cm off
        direction = rng.normal(size=3)
        samples[i]["tip_cam_m"] = (
            np.array(samples[i]["tip_cam_m"])
            + direction / np.linalg.norm(direction) * rng.uniform(0.02, 0.05)
        ).tolist()
    record = post(client, samples).json()
    mask = record["inlier_mask"]
    assert [mask[i] for i in wrong] == [False] * 4
    assert sum(mask) >= 54 and record["n_inliers"] == sum(mask)
    assert min(record["residuals_mm"][i] for i in wrong) > 15
    rotation_error_deg, translation_error_mm = pose_errors(T_of(record), camera.T_base_cam)
    assert rotation_error_deg < 0.1 and translation_error_mm < 2.0


def test_samples_on_a_line_but_for_one_outlier_are_refused(client):
    """Spread that only an outlier gave: the fit rejects it and what it kept is a line, so the
    rotation about it is unobservable; nothing is stored."""
    camera = true_camera()
    lo, hi = target_box(JobSpec(dimension=1))
    rng = np.random.default_rng(5)
    samples = []
    for p_base_m in rng.uniform(lo, hi, (40, 3)):
        q_rad = kinematics.ik(p_base_m, workspace.home_joints_rad(1))
        tip_cam_m = camera.to_camera(kinematics.fk(q_rad)[0]) + rng.normal(0.0, NOISE_M, 3)
        samples.append({"tip_cam_m": tip_cam_m.tolist(), "joints_rad": q_rad.tolist()})
    q_off = kinematics.ik((lo + hi) / 2 + [0.0, 0.0, 0.2], workspace.home_joints_rad(1))
    off_line_cam_m = camera.to_camera(kinematics.fk(q_off)[0]) + [0.03, 0.0, 0.0]  # and a bad sighting
    samples.append({"tip_cam_m": off_line_cam_m.tolist(), "joints_rad": q_off.tolist()})
    errors = field_errors(post(client, samples))
    assert "lie on one line" in errors["samples"] and "rejected as outliers" in errors["samples"]
    assert client.get("/calibrations").json()["total"] == 0


def test_sigmas_cover_the_true_error_over_20_cells(client):
    """Deterministic: 20 seeded cells, each its own camera placement (within 10 deg / 10 cm of the
    default) and samples; the true errors are within 3 sigma in at least 18, and the sigmas are
    the size of the errors, not a safe overestimate (median ratio between 1/3 and 3)."""
    covered, ratios = 0, []
    for seed in range(20):
        rng = np.random.default_rng([seed, 99])
        camera = true_camera(rng.uniform(-10, 10, 3), rng.uniform(-0.1, 0.1, 3))
        record = post(client, cell_samples(camera, seed=100 + seed), kinematics=NOMINAL_ARM).json()
        rotation_error_deg, translation_error_mm = pose_errors(T_of(record), camera.T_base_cam)
        rotation_sigma_deg, translation_sigma_mm = (
            record["rotation_sigma_deg"],
            record["translation_sigma_mm"],
        )
        covered += (
            rotation_error_deg <= 3 * rotation_sigma_deg and translation_error_mm <= 3 * translation_sigma_mm
        )
        ratios.append((rotation_error_deg / rotation_sigma_deg, translation_error_mm / translation_sigma_mm))
    assert covered >= 18, covered
    median = np.median(ratios, axis=0)
    assert np.all(median > 1 / 3) and np.all(median < 3), median


def test_the_tool_offset_is_the_tip_the_fit_uses(client):
    camera, tool_m = true_camera(), [0.01, -0.02, 0.2]
    samples = cell_samples(camera, seed=4, tool_offset_m=np.array(tool_m))
    right = post(client, samples, tool_offset_m=tool_m).json()
    assert right["tool_offset_m"] == tool_m and right["residual_rms_mm"] < 1.1
    rotation_error_deg, translation_error_mm = pose_errors(T_of(right), camera.T_base_cam)
    assert rotation_error_deg < 0.1 and translation_error_mm < 2.0
    # With the default needle instead, every tip is off by the same base-frame vector (the needle
    # is kept vertical): the residuals cannot see it, the camera position takes all of it.
    wrong = post(client, samples).json()
    shift_mm = (
        np.linalg.norm(kinematics.R_BASE_TOOL_DOWN @ (np.array(tool_m) - kinematics.TOOL_OFFSET_M)) * 1e3
    )
    assert wrong["residual_rms_mm"] < 1.1
    assert abs(pose_errors(T_of(wrong), camera.T_base_cam)[1] - shift_mm) < 3.0


def test_without_covariances_there_are_no_model_sigmas_and_samples_keep_their_shape(client):
    """The weighted fit's own sigmas need the samples' covariances (tests/api/test_anisotropic_noise.py
    has them); without, they are null and the stored samples are the posted ones, no null key."""
    samples = cell_samples(true_camera(), seed=15, n=12)
    record = post(client, samples).json()
    assert record["rotation_sigma_model_deg"] is None and record["translation_sigma_model_mm"] is None
    assert record["samples"] == samples and record["rotation_sigma_deg"] > 0


def test_too_few_inliers_for_a_bootstrap_give_null_sigmas_saying_why(client):
    record = post(client, cell_samples(true_camera(), seed=5, n=5)).json()
    assert record["n_samples"] == 5
    assert record["rotation_sigma_deg"] is None and record["translation_sigma_mm"] is None
    assert "too few for a bootstrap" in record["sigma_detail"]


# -- refusals ------------------------------------------------------------------------------------


def test_every_bad_body_is_a_422_naming_the_field(client):
    camera = true_camera()
    good = cell_samples(camera, seed=6, n=8)

    errors = field_errors(post(client, good[:2]))
    assert "at least 3 samples" in errors["samples"] and "got 2" in errors["samples"]

    # On one line (base frame): the rotation about it cannot be seen.
    line = []
    for s in np.linspace(0, 1, 10):
        q_rad = kinematics.ik(BOX_LO_M + s * (BOX_HI_M - BOX_LO_M), Q_HOME_RAD)
        line.append(
            {"tip_cam_m": camera.to_camera(kinematics.fk(q_rad)[0]).tolist(), "joints_rad": q_rad.tolist()}
        )
    errors = field_errors(post(client, line))
    assert "lie on one line" in errors["samples"] and "not observable" in errors["samples"]

    nan = json.dumps({"samples": good}).replace(str(good[3]["tip_cam_m"][1]), "NaN", 1)
    r = client.post("/calibrations", content=nan, headers={"Content-Type": "application/json"})
    assert "finite" in field_errors(r)["samples.3.tip_cam_m.1"]

    five = [dict(s) for s in good]
    five[2] = {**five[2], "joints_rad": five[2]["joints_rad"][:5]}
    assert "at least 6 items" in field_errors(post(client, five))["samples.2.joints_rad"]

    outside = [dict(s) for s in good]
    outside[5] = {**outside[5], "joints_rad": [0.0, -1.0, 3.5, 0.0, -1.5, 0.0]}
    msg = field_errors(post(client, outside))["samples.5.joints_rad"]
    assert "joint 2 (elbow) is 3.5000 rad, outside the UR10's limits" in msg

    errors = field_errors(post(client, good, model_id="0" * 32))
    assert "no model with id" in errors["model_id"]

    errors = field_errors(post(client, [{**good[0], "pose": [1, 2, 3]}, *good[1:]]))
    assert "samples.0.pose" in errors  # extra fields are refused, not ignored

    far = [good[0], {**good[1], "tip_cam_m": [0, 0, 1e6]}, *good[2:]]
    assert "less than or equal to 100" in field_errors(post(client, far))["samples.1.tip_cam_m.2"]
    assert "tool_offset_m" in field_errors(post(client, good, tool_offset_m=[0.0, 0.0, 5.0]))
    assert client.get("/calibrations").json()["total"] == 0  # nothing refused was stored


def test_more_samples_than_the_setting_allows_is_a_422_naming_it(settings):
    with TestClient(create_app(settings.model_copy(update={"calibration_max_samples": 10}))) as c:
        errors = field_errors(post(c, cell_samples(true_camera(), seed=7, n=11)))
        assert "HANDEYE_CALIBRATION_MAX_SAMPLES" in errors["samples"] and "got 11" in errors["samples"]
        assert post(c, cell_samples(true_camera(), seed=7, n=10)).status_code == 201


def test_posting_needs_the_key_when_one_is_set_and_reading_does_not(settings):
    with TestClient(create_app(settings.model_copy(update={"api_key": KEY}))) as c:
        samples = cell_samples(true_camera(), seed=8, n=12)
        for headers in ({}, {"X-API-Key": "wrong"}):
            assert c.post("/calibrations", json={"samples": samples}, headers=headers).status_code == 401
        # The key is checked before the body: a client can test its key with an empty body.
        assert c.post("/calibrations", json={}).status_code == 401
        assert c.post("/calibrations", json={}, headers={"X-API-Key": KEY}).status_code == 422
        assert c.get("/calibrations").json()["total"] == 0
        r = c.post("/calibrations", json={"samples": samples}, headers={"X-API-Key": KEY})
        assert r.status_code == 201
        assert c.get(r.headers["location"]).status_code == 200
        assert c.get(r.headers["location"] + "?format=ros2").status_code == 200
        assert "security" in c.get("/openapi.json").json()["paths"]["/calibrations"]["post"]


# -- reading back ----------------------------------------------------------------------------------


def test_get_one_list_newest_first_pages_and_the_model_filter(client):
    model_id = register_untrained_model(client.app.state.sessions, {"dimension": 3, "sim": "kinematic"})
    camera = true_camera()
    ids = []
    for seed in range(5):
        extra = {"model_id": model_id} if seed % 2 == 0 else {}
        ids.append(post(client, cell_samples(camera, seed=20 + seed, n=12), **extra).json()["id"])
    newest_first = ids[::-1]

    page = client.get("/calibrations?limit=2&offset=1").json()
    assert page["total"] == 5 and page["limit"] == 2 and page["offset"] == 1
    assert [c["id"] for c in page["items"]] == newest_first[1:3]
    assert all(c["samples"] is None for c in page["items"])  # lists stay small
    everything = client.get("/calibrations").json()
    assert [c["id"] for c in everything["items"]] == newest_first
    created = [datetime.fromisoformat(c["created_at"]) for c in everything["items"]]
    assert created == sorted(created, reverse=True)

    linked = client.get(f"/calibrations?model_id={model_id}").json()
    assert linked["total"] == 3 and [c["id"] for c in linked["items"]] == [ids[4], ids[2], ids[0]]
    assert all(c["model_id"] == model_id for c in linked["items"])
    assert client.get("/calibrations?model_id=nobody").json() == {
        "items": [],
        "total": 0,
        "limit": 50,
        "offset": 0,
    }

    one = client.get(f"/calibrations/{ids[0]}").json()
    assert one["id"] == ids[0] and one["model_id"] == model_id and len(one["samples"]) == 12

    r = client.get("/calibrations/" + "f" * 32)
    assert r.status_code == 404 and "no calibration with id" in r.json()["detail"]
    assert client.get("/calibrations?limit=0").status_code == 422


def test_on_postgresql_too(settings, pg_url):
    app = create_app(settings.model_copy(update={"database_url": pg_url}))
    with TestClient(app) as c:
        camera = true_camera()
        model_id = register_untrained_model(app.state.sessions, {"dimension": 3, "sim": "kinematic"})
        r = post(c, cell_samples(camera, seed=9), model_id=model_id)
        assert r.status_code == 201, r.text
        record = r.json()
        rotation_error_deg, translation_error_mm = pose_errors(T_of(record), camera.T_base_cam)
        assert rotation_error_deg < 0.1 and translation_error_mm < 2.0
        assert c.get(r.headers["location"]).json() == record
        assert c.get(f"/calibrations?model_id={model_id}").json()["total"] == 1
        assert yaml.safe_load(c.get(r.headers["location"] + "?format=easy_handeye").text)["transform"]
