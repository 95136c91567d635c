"""``POST /calibrations/plan`` end to end through the real app on SQLite: a synthetic cell whose
camera only the test knows follows the plan pose by pose, and the calibration it posts is within
the goal of the truth; the first poses spread, the goal is met, and every refusal names its field."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from services.calibration.fit import pose_errors
from services.cell.client import HandEyeClient
from services.cell.drive import drive
from services.cell.planned import CalibrationGoal
from services.robot import kinematics, workspace
from services.spec import CameraSpec, JobSpec
from services.task.env import target_box
from tests.conftest import exact_arm, register_untrained_model


@pytest.fixture
def settings(settings):
    return exact_arm(settings)  # these cells' arms are the nominal UR10: the plan's goal is the whole sigma


NOISE_MM = 0.5
BOX_LO_M, BOX_HI_M = target_box(JobSpec())


def field_errors(r) -> dict[str, str]:
    assert r.status_code == 422, r.text
    return {e["field"]: e["msg"] for e in r.json()["detail"]}


@pytest.fixture
def model_id(client) -> str:
    return register_untrained_model(client.app.state.sessions, {"dimension": 3, "sim": "kinematic"})


def test_a_cell_that_follows_the_plan_is_calibrated_to_the_goal(client, model_id):
    camera = CameraSpec().pose().moved((6, -4, 9), (0.05, -0.03, 0.02))
    rng = np.random.default_rng(3)
    goal = {"rotation_sigma_deg": 0.06, "translation_sigma_mm": 0.6}
    samples: list[dict] = []
    answers = []
    for _ in range(45):
        r = client.post(
            "/calibrations/plan",
            json={"model_id": model_id, "samples": samples, "camera_noise_mm": NOISE_MM, "goal": goal},
        )
        assert r.status_code == 200, r.text
        answer = r.json()
        answers.append(answer)
        if answer["goal_met"]:
            break
        q_rad = np.array(answer["next"]["joints_rad"])
        tip_base_m = kinematics.fk(q_rad)[0]
        np.testing.assert_allclose(tip_base_m, answer["next"]["tip_base_m"], atol=1e-9)
        assert np.all(tip_base_m >= BOX_LO_M - 1e-9) and np.all(tip_base_m <= BOX_HI_M + 1e-9)
        seen = camera.to_camera(tip_base_m) + rng.normal(0, NOISE_MM * 1e-3, 3)
        samples.append({"tip_cam_m": seen.tolist(), "joints_rad": q_rad.tolist()})
    assert answers[-1]["goal_met"], answers[-1]
    # The camera is unknown at first: the first four poses spread over the box, no fit, no sigma.
    assert [a["phase"] for a in answers[:4]] == ["spread"] * 4
    assert all(a["T_base_cam"] is None and a["rotation_sigma_deg"] is None for a in answers[:4])
    first = np.array([a["next"]["tip_base_m"] for a in answers[:4]])
    assert np.min(np.linalg.norm(first[:, None] - first[None], axis=2) + np.eye(4)) > 0.4
    # Then each answer plans against the fit, and its sigmas shrink to the goal.
    assert all(a["phase"] == "optimal" for a in answers[4:])
    sigmas = [a["translation_sigma_mm"] for a in answers[4:]]
    assert sigmas[-1] <= 0.6 and sigmas[-1] < sigmas[0] / 2
    assert 8 <= len(samples) <= 35, len(samples)
    assert answers[-1]["candidates"] == 125 and answers[-1]["box_base_m"]["lo"] == BOX_LO_M.tolist()

    covs = np.eye(3) * NOISE_MM**2
    record = client.post(
        "/calibrations",
        json={"samples": [s | {"tip_cov_cam_mm2": covs.tolist()} for s in samples], "model_id": model_id},
    ).json()
    rotation_error_deg, translation_error_mm = pose_errors(np.array(record["T_base_cam"]), camera.T_base_cam)
    assert rotation_error_deg <= 3 * record["rotation_sigma_model_deg"] and rotation_error_deg < 0.2
    assert translation_error_mm <= 3 * record["translation_sigma_model_mm"] and translation_error_mm < 2.0
    # The plan's sigma is the stored calibration's model sigma: the goal it met is the record's.
    planned_mm = answers[-1]["translation_sigma_mm"]
    np.testing.assert_allclose(record["translation_sigma_model_mm"], planned_mm, rtol=0.05)


def test_a_box_the_client_allows_and_its_own_home(client):
    lo, hi = [-1.0, -0.3, -0.3], [-0.7, 0.0, 0.0]
    r = client.post(
        "/calibrations/plan",
        json={
            "box_base_m": {"lo": lo, "hi": hi},
            "home_joints_rad": workspace.home_joints_rad(3).tolist(),
            "camera_noise_mm": 1.0,
        },
    )
    assert r.status_code == 200, r.text
    tip = np.array(r.json()["next"]["tip_base_m"])
    assert np.all(tip >= np.array(lo) - 1e-9) and np.all(tip <= np.array(hi) + 1e-9)


def test_the_first_poses_need_no_noise(client, model_id):
    """Issue 31: a camera whose sightings carry their covariances says its noise with its first
    sample; before it, the plan spreads its poses and needs none (it was a 422 on camera_noise_mm)."""
    r = client.post("/calibrations/plan", json={"model_id": model_id, "samples": []})
    assert r.status_code == 200 and r.json()["phase"] == "spread", r.text


@pytest.mark.parametrize(
    ("body", "field", "complaint"),
    [
        (
            {
                "model_id": "0" * 32,
                "samples": [
                    {"tip_cam_m": [0.0, 0.0, 1.7], "joints_rad": [0.0, -1.0, 1.5, -2.0, -1.5708, 0.0]}
                ],
            },
            "camera_noise_mm",
            "camera_noise_mm is needed",
        ),
        # A rule across fields names the field it asks for, not the body (issue 35, 6).
        ({"camera_noise_mm": 0.5}, "box_base_m", "box_base_m is needed without model_id"),
        ({"camera_noise_mm": 0.5}, "home_joints_rad", "or both box_base_m and home_joints_rad"),
        (
            {"camera_noise_mm": 0.5, "box_base_m": {"lo": [-0.8, -0.3, 0.0], "hi": [-0.6, 0.2, 0.1]}},
            "home_joints_rad",
            "home_joints_rad is needed without model_id",
        ),
        ({"camera_noise_mm": -1, "model_id": "0" * 32}, "camera_noise_mm", "greater than 0"),
        ({"camera_noise_mm": 0.5, "model_id": "f" * 32}, "model_id", "no model with id"),
        (
            {
                "camera_noise_mm": 0.5,
                "box_base_m": {"lo": [-0.8, -0.3, 0.0], "hi": [-0.8, 0.2, 0.0]},
                "home_joints_rad": [0.0, -1.0, 1.5, -2.0, -1.5708, 0.0],
            },
            "box_base_m",
            "spans fewer than 2 axes",
        ),
        (
            {
                "camera_noise_mm": 0.5,
                "box_base_m": {"lo": [3.0, 3.0, 3.0], "hi": [3.5, 3.5, 3.5]},
                "home_joints_rad": [0.0, -1.0, 1.5, -2.0, -1.5708, 0.0],
            },
            "box_base_m",
            "reachable",
        ),
        (  # metres, not millimetres: the same bound as POST /calibrations'
            {"camera_noise_mm": 0.5, "model_id": "0" * 32, "tool_offset_m": [0.0, 0.0, 150.0]},
            "tool_offset_m",
            "a tool tip 150 m from the flange; at most 0.5 m",
        ),
    ],
)
def test_a_bad_plan_request_names_what_is_wrong(client, body, field, complaint):
    errors = field_errors(client.post("/calibrations/plan", json=body))
    assert field in errors and complaint in errors[field], errors


def test_drive_calibrate_moves_where_the_plan_says_and_scores_by_the_truth(client, model_id):
    """``handeye drive --mode calibrate`` on the simulated cell: no episodes, only planned moves,
    the goal met, the calibration within 3 of its sigmas of the hidden camera (0.6 mm: the goal) and
    touches through it; ``moves`` counts every move, the touches' included."""
    report = drive(
        "",
        model_id,
        camera_offset_deg=15.0,
        camera_offset_m=0.08,
        noise_mm=NOISE_MM,
        seed=4,
        touches=3,
        progress=False,
        client=HandEyeClient(http=client),
        mode="calibrate",
        goal=CalibrationGoal(0.06, 0.6),
    )
    assert report["mode"] == "calibrate" and report["goal_met"] is True
    assert report["n_samples"] == report["calibration_moves"] <= 35
    assert report["moves"] == report["calibration_moves"] + 2 * 3  # home and the goal, each touch
    assert report["rotation_error_deg"] < 0.2 and report["translation_error_mm"] < 2.0, report
    assert report["rotation_within_3_sigma"] and report["translation_within_3_sigma"], report
    assert report["translation_sigma_mm"] <= 0.6 and report["touch_median_error_mm"] < 2.0, report
    assert "episodes" not in report


def test_drive_calibrate_refuses_a_dry_run(client, model_id):
    with pytest.raises(ValueError, match="a dry run cannot calibrate"):
        drive("", model_id, dry_run=True, mode="calibrate", progress=False, client=HandEyeClient(http=client))


# -- a camera that moved ---------------------------------------------------------------------------


def random_samples(camera, rng, n: int, weighted: bool = True) -> list[dict]:
    samples = []
    for p in rng.uniform(BOX_LO_M, BOX_HI_M, (n, 3)):
        q_rad = kinematics.ik(p, workspace.home_joints_rad(3))
        seen = camera.to_camera(kinematics.fk(q_rad)[0]) + rng.normal(0, NOISE_MM * 1e-3, 3)
        sample = {"tip_cam_m": seen.tolist(), "joints_rad": q_rad.tolist()}
        if weighted:
            sample["tip_cov_cam_mm2"] = (np.eye(3) * NOISE_MM**2).tolist()
        samples.append(sample)
    return samples


@pytest.mark.parametrize("weighted", [True, False])
def test_a_check_finds_a_bumped_camera_and_passes_an_unmoved_one(client, weighted):
    camera = CameraSpec().pose().moved((5, -3, 8), (0.05, 0.0, -0.02))
    rng = np.random.default_rng(11)
    calibration_id = client.post(
        "/calibrations", json={"samples": random_samples(camera, rng, 25, weighted)}
    ).json()["id"]
    extra = {} if weighted else {"camera_noise_mm": NOISE_MM}

    def check(cam, n):
        r = client.post(
            f"/calibrations/{calibration_id}/check",
            json={"samples": random_samples(cam, rng, n, weighted), **extra},
        )
        assert r.status_code == 200, r.text
        return r.json()

    unmoved = [check(camera, 5) for _ in range(20)]
    assert sum(c["moved"] for c in unmoved) <= 2, [c["statistic"] for c in unmoved]
    assert all(c["dof"] == 15 and 30.0 < c["threshold"] < 31.0 for c in unmoved)  # chi-square 15 dof at 99 %
    for bumped in (camera.moved((1.0, 0, 0), (0, 0, 0)), camera.moved((0, 0, 0), (0.005, 0, 0))):
        one = check(bumped, 1)
        assert one["moved"] and one["rotation_deg"] is None and one["p_value"] < 1e-3, one
        five = check(bumped, 5)
        assert five["moved"], five
    turned = check(camera.moved((1.0, 0, 0), (0, 0, 0)), 5)
    assert 0.8 < turned["rotation_deg"] < 1.2, turned
    shifted = check(camera.moved((0, 0, 0), (0.005, 0, 0)), 5)
    assert 3.0 < shifted["translation_mm"] < 7.0 and 3.0 < shifted["shift_mm"] < 7.0, shifted


def test_a_bad_check_names_what_is_wrong(client):
    camera = CameraSpec().pose()
    rng = np.random.default_rng(12)
    calibration_id = client.post("/calibrations", json={"samples": random_samples(camera, rng, 12)}).json()[
        "id"
    ]
    unweighted = random_samples(camera, rng, 2, weighted=False)
    path = f"/calibrations/{calibration_id}/check"
    errors = field_errors(client.post(path, json={"samples": unweighted}))
    assert "camera_noise_mm is needed" in errors["camera_noise_mm"], errors
    # Issue 35, 6: an empty list was blamed on the body; it is the samples', saying what they take.
    r = client.post(path, json={"samples": [], "camera_noise_mm": 0.5})
    assert r.json()["detail"][0]["loc"] == ["body", "samples"], r.text
    assert "a check needs at least 1 sample" in field_errors(r)["samples"]
    mixed = random_samples(camera, rng, 2) + unweighted
    errors = field_errors(client.post(path, json={"samples": mixed, "camera_noise_mm": 0.5}))
    assert "2 of 4 samples carry tip_cov_cam_mm2" in errors["samples"], errors
    r = client.post(f"/calibrations/{'0' * 32}/check", json={"samples": unweighted, "camera_noise_mm": 0.5})
    assert r.status_code == 404 and "no calibration with id" in r.text


def test_drive_reach_goes_through_the_calibration_and_checks_a_stored_one(client):
    """``--mode reach``: a planned calibration, then each target in one move through it (the
    verifying sighting done); a second session on the same cell checks that calibration (3
    moves, unmoved) and reaches through it with no calibration moves; a bumped camera is found
    and calibrated anew."""
    # A 5 mm model: its done allows for 0.5 mm of noise (a 2 mm one's threshold would be 0.35 mm).
    model_id = register_untrained_model(
        client.app.state.sessions, {"dimension": 3, "sim": "kinematic", "tolerance_m": 0.005}
    )
    common: dict[str, Any] = dict(camera_offset_deg=15.0, camera_offset_m=0.08, noise_mm=NOISE_MM,
                                  progress=False, client=HandEyeClient(http=client), mode="reach",
                                  targets=6)  # fmt: skip
    first = drive("", model_id, seed=4, **common)
    assert first["calibration_moves"] >= 10 and first["through_calibration"] == 6
    # An untrained policy cannot close a loop: every target here was reached in the one move.
    assert first["reached_fraction"] == 1.0 and first["reach_moves_per_target"] == 1.0, first["episodes"]
    assert first["done_fraction"] == 1.0 and first["done_but_missed"] == 0
    assert first["moves"] == first["calibration_moves"] + 6
    again = drive("", model_id, seed=4, calibration_id=first["calibration_id"], **common)
    assert again["check"]["moved"] is False and again["check"]["check_moves"] == 3
    assert again["calibration_id"] == first["calibration_id"] and again["calibration_moves"] == 0
    assert again["moves"] == 3 + 6 and again["reached_fraction"] == 1.0
    bumped = drive(
        "", model_id, seed=5, calibration_id=first["calibration_id"], **common
    )  # another placement
    assert bumped["check"]["moved"] is True and bumped["check"]["rotation_deg"] > 0.5, bumped["check"]
    assert bumped["calibration_id"] != first["calibration_id"] and bumped["reached_fraction"] == 1.0
    # The check's 3 samples are of the moved camera: the new calibration starts from them.
    assert bumped["n_samples"] == bumped["calibration_moves"] + 3
