"""The robot side of the closed loop: the simulated cell in its own process, the dry-run robot, the
HTTP client's error mapping against the real app, and ``handeye drive``'s loop and exit codes."""

from __future__ import annotations

import io
import os
import signal

import numpy as np
import pytest
from fastapi.testclient import TestClient

from api.main import create_app
from handeye.cli import main
from services.cell.client import HandEyeClient, Sample, ServiceError
from services.cell.drive import drive
from services.cell.dry_run import DryRunRobot
from services.cell.protocol import Camera, Robot
from services.cell.simulated import CellError, SimulatedCell
from services.robot import kinematics
from services.spec import JobSpec
from services.task.env import home_joints_rad, target_box
from tests.conftest import free_port, register_untrained_model

SPEC_3D = JobSpec()
CAMERA = SPEC_3D.camera.pose()
BOX_LO_M, BOX_HI_M = target_box(SPEC_3D)
HOME_RAD = home_joints_rad(SPEC_3D)


@pytest.fixture(scope="module")
def cell():
    """One noiseless cell for the tests that only read it (starting a child costs ~1.5 s)."""
    with SimulatedCell(CAMERA, noise_mm=0.0, seed=0) as c:
        yield c


# -- the simulated cell ---------------------------------------------------------------------------


def test_cell_runs_in_its_own_process_and_is_a_robot_and_a_camera(cell):
    assert cell.pid != os.getpid()
    assert isinstance(cell, Robot) and isinstance(cell, Camera)


@pytest.mark.parametrize("corner", [0.5, 0.0, 1.0, 0.25])
def test_movej_returns_settled_at_fk_of_the_goal(cell, corner):
    q_goal = kinematics.ik(BOX_LO_M + corner * (BOX_HI_M - BOX_LO_M), HOME_RAD)
    cell.movej(HOME_RAD)
    cell.movej(q_goal)
    cell.place_target(BOX_LO_M)
    _, tip_base_m = cell.truth()
    assert np.linalg.norm(tip_base_m - kinematics.fk(q_goal)[0]) < 1e-4  # 0.1 mm
    np.testing.assert_allclose(cell.joints_rad(), q_goal, atol=1e-4)


def test_see_without_noise_is_the_truth_in_the_camera_frame(cell):
    cell.movej(HOME_RAD)
    cell.place_target(BOX_LO_M + 0.3 * (BOX_HI_M - BOX_LO_M))
    target_cam_m, tip_cam_m = cell.see()
    target_base_m, tip_base_m = cell.truth()
    np.testing.assert_allclose(target_cam_m, CAMERA.to_camera(target_base_m), atol=1e-12)
    np.testing.assert_allclose(tip_cam_m, CAMERA.to_camera(tip_base_m), atol=1e-12)
    np.testing.assert_array_equal(cell.camera_pose().T_base_cam, CAMERA.T_base_cam)


def test_camera_noise_has_the_asked_std_per_axis_independent_and_seeded():
    noise_mm, n = 0.5, 2000
    target_base_m = (BOX_LO_M + BOX_HI_M) / 2
    with SimulatedCell(CAMERA, noise_mm=noise_mm, seed=7) as noisy:
        noisy.movej(HOME_RAD)
        noisy.place_target(target_base_m)
        true_target_base_m, true_tip_base_m = noisy.truth()
        seen = np.array([np.concatenate(noisy.see()) for _ in range(n)])
    truth_cam = np.concatenate([CAMERA.to_camera(true_target_base_m), CAMERA.to_camera(true_tip_base_m)])
    noise = (seen - truth_cam) * 1e3  # mm, 6 columns: target x y z, tip x y z
    # With n = 2000 the std of one axis is known to 1.6 %; its mean to 0.011 mm.
    np.testing.assert_allclose(noise.std(axis=0), noise_mm, rtol=0.06)
    assert np.abs(noise.mean(axis=0)).max() < 0.05
    correlation = np.corrcoef(noise.T) - np.eye(6)  # every axis of every point on its own draw
    assert np.abs(correlation).max() < 0.1
    with SimulatedCell(CAMERA, noise_mm=noise_mm, seed=7) as again:
        again.movej(HOME_RAD)
        again.place_target(target_base_m)
        np.testing.assert_array_equal(np.concatenate(again.see()), seen[0])


def test_child_errors_surface_with_the_childs_message_and_the_cell_keeps_serving():
    with SimulatedCell(CAMERA) as fresh:
        with pytest.raises(CellError, match="place one first") as info:
            fresh.see()
        assert info.value.child_traceback is not None and "Traceback" in info.value.child_traceback
        with pytest.raises(CellError, match="must be 6 finite joint angles"):
            fresh.movej([0.0] * 5)
        with pytest.raises(CellError, match=r"q_rad: joint 2 \(elbow\) is 4.0000 rad, outside"):
            fresh.movej([0.0, -1.0, 4.0, -1.5, -1.5, 0.0])
        with pytest.raises(CellError, match="3 finite numbers"):
            fresh.place_target([0.0, float("nan"), 0.0])
        assert fresh.joints_rad().shape == (6,)  # a refused call leaves the child answering
    with pytest.raises(CellError, match="closed"):
        fresh.joints_rad()
    with pytest.raises(ProcessLookupError):
        os.kill(fresh.pid, 0)  # close() waited for the child to exit


def test_a_bad_cell_config_surfaces_from_the_child():
    with pytest.raises(CellError, match="noise_mm must be a finite number >= 0"):
        SimulatedCell(CAMERA, noise_mm=-1.0)


def test_a_dead_child_is_reported_with_its_exit_code():
    with SimulatedCell(CAMERA) as doomed:
        os.kill(doomed.pid, signal.SIGKILL)
        with pytest.raises(CellError, match=f"pid {doomed.pid}\\) exited with code -9 during joints_rad"):
            doomed.joints_rad()


def test_dry_run_robot_prints_goals_and_never_moves(cell):
    cell.movej(HOME_RAD)
    out = io.StringIO()
    dry = DryRunRobot(cell, out)
    assert isinstance(dry, Robot)
    goal = kinematics.ik(BOX_HI_M, HOME_RAD)
    dry.movej(goal)
    np.testing.assert_allclose(dry.joints_rad(), HOME_RAD, atol=1e-4)
    assert "dry run: movej" in out.getvalue() and "not sent" in out.getvalue()
    assert len(dry.goals_rad) == 1 and np.array_equal(dry.goals_rad[0], goal)


# -- the HTTP client against the real app ----------------------------------------------------------


def test_client_404_carries_the_services_message(client):
    api = HandEyeClient(http=client)
    with pytest.raises(ServiceError) as info:
        api.model("no-such-model")
    assert info.value.status == 404
    assert str(info.value) == "GET /models/no-such-model: HTTP 404: no model with id 'no-such-model'"
    with pytest.raises(ServiceError, match=r"HTTP 404: no model with id 'a\?limit=1'"):
        api.model("a?limit=1")  # quoted: an id cannot turn into a query (or another path)


def test_client_422_names_every_field_the_service_refused(client):
    model_id = register_untrained_model(client.app.state.sessions, {"dimension": 2, "sim": "kinematic"})
    api = HandEyeClient(http=client)
    q_home = api.model(model_id)["home_joints_rad"]
    with pytest.raises(ServiceError) as info:
        api.act(model_id, [0.0, 0.0, -1.0], [0.0, 0.0, 1.7], q_home, None, camera_noise_mm=0.0)
    assert info.value.status == 422
    assert [f for f, _ in info.value.fields] == ["target_cam_m"]
    assert str(info.value).startswith(f"POST /models/{model_id}/act: HTTP 422: target_cam_m: ")
    assert "depth" in str(info.value)

    bad_spec = client.post("/jobs", json={"dimension": 4, "tolerance_m": -1})
    error = ServiceError.from_response(bad_spec)
    assert error.status == 422 and {f for f, _ in error.fields} == {"dimension", "tolerance_m"}
    assert "allowed: 1 <= dimension <= 3" in str(error)


def test_client_401_says_how_to_give_the_key(settings):
    keyed = settings.model_copy(update={"api_key": "sesame"})
    with TestClient(create_app(keyed)) as c:
        error = ServiceError.from_response(c.post("/jobs", json={}))
    assert error.status == 401
    assert "X-API-Key" in str(error) and "--api-key or HANDEYE_API_KEY" in str(error)


def test_client_refuses_non_finite_vectors_before_sending(client):
    api = HandEyeClient(http=client)
    with pytest.raises(ValueError, match="tip_cam_m must be finite"):
        api.act("m", [0, 0, 1], [0, float("nan"), 1], [0] * 6)
    with pytest.raises(ValueError, match="joints_rad must have 6 numbers, got 5"):
        api.calibrate([Sample(np.zeros(3), np.zeros(5))])


def test_client_connection_refused_names_the_url():
    url = f"http://127.0.0.1:{free_port()}"
    with HandEyeClient(url, timeout_s=5) as api, pytest.raises(ServiceError) as info:
        api.model("m")
    assert info.value.status is None
    assert f"cannot reach the handeye service at {url}" in str(info.value)


@pytest.mark.slow
def test_client_over_real_http(make_service):
    service = make_service()
    service.start_api()
    with HandEyeClient(service.base_url) as api:
        with pytest.raises(ServiceError, match="HTTP 404: no model with id 'nope'"):
            api.model("nope")
        with pytest.raises(ServiceError, match="POST /models/nope/act: HTTP 404"):
            api.act("nope", [0, 0, 1.6], [0, 0, 1.7], HOME_RAD)


# -- handeye drive ----------------------------------------------------------------------------------


def test_drive_dry_run_steps_every_episode_and_never_moves(client):
    model_id = register_untrained_model(client.app.state.sessions, {"dimension": 2, "sim": "kinematic"})
    out = io.StringIO()
    report = drive(
        "",
        model_id,
        targets=2,
        camera_offset_deg=5.0,
        camera_offset_m=0.02,
        noise_mm=0.5,
        seed=3,
        touches=4,
        dry_run=True,
        progress=True,
        out=out,
        client=HandEyeClient(http=client),
    )
    assert report["dry_run"] is True and report["targets"] == 2 and len(report["episodes"]) == 2
    assert report["calibration_id"] is None and "dry run" in report["calibration_error"]
    assert report["touch_median_error_mm"] is None
    # The arm stayed home, so no episode was done and each took every allowed step.
    assert report["max_steps_taken"] == report["max_steps"] == 16 and report["done_fraction"] == 0.0
    assert report["act_calls"] == 32 and report["act_latency_ms_p50"] > 0
    printed = out.getvalue()
    assert printed.count("dry run: movej") == 2 * (1 + 16)  # home, then each step's goal
    assert "target 2/2" in printed
    for key in (
        "reached_fraction",
        "median_error_mm",
        "p95_error_mm",
        "max_error_mm",
        "mean_steps",
        "rotation_error_deg",
        "translation_error_mm",
        "rotation_sigma_deg",
        "translation_sigma_mm",
        "n_samples",
        "n_inliers",
        "camera_offset_deg",
        "camera_offset_m",
        "noise_mm",
        "seed",
    ):
        assert key in report, key


def test_drive_calibrates_from_the_samples_and_touches_through_the_calibration(client):
    """An untrained policy misses, but its settled poses spread over the box and a noiseless
    camera sees each one: the calibration is exact, and so are the touches through it."""
    model_id = register_untrained_model(client.app.state.sessions, {"dimension": 2, "sim": "kinematic"})
    report = drive(
        "",
        model_id,
        targets=3,
        camera_offset_deg=10.0,
        camera_offset_m=0.05,
        noise_mm=0.0,
        seed=5,
        touches=3,
        progress=False,
        client=HandEyeClient(http=client),
    )
    assert report["placement_inside_trained_range"] is False  # a fixed-camera model, a moved camera
    assert report["calibration_error"] is None and isinstance(report["calibration_id"], str)
    # "all": one sample per settled pose, home included, so one more than the moves each episode.
    assert report["n_samples"] == report["samples_sent"] == sum(e["steps"] + 1 for e in report["episodes"])
    assert report["rotation_error_deg"] < 1e-3 and report["translation_error_mm"] < 0.05, report
    assert report["touches_unreachable"] == 0 and report["touch_median_error_mm"] < 0.2, report
    final = drive(
        "",
        model_id,
        targets=3,
        camera_offset_deg=10.0,
        camera_offset_m=0.05,
        seed=5,
        touches=0,
        samples="final",
        progress=False,
        client=HandEyeClient(http=client),
    )
    assert final["n_samples"] == 3 and final["touch_median_error_mm"] is None
    assert [e["error_mm"] for e in final["episodes"]] == [e["error_mm"] for e in report["episodes"]]  # seeded


def test_drive_checks_the_key_before_it_drives(settings):
    keyed = settings.model_copy(update={"api_key": "sesame"})
    app = create_app(keyed)
    with TestClient(app) as c:
        model_id = register_untrained_model(app.state.sessions, {"dimension": 2, "sim": "kinematic"})
        out = io.StringIO()
        with pytest.raises(ServiceError, match="POST /calibrations: HTTP 401") as info:
            drive("", model_id, targets=2, out=out, client=HandEyeClient(http=c))
        assert info.value.status == 401 and "target 1" not in out.getvalue()  # no episode was run
        HandEyeClient(api_key="sesame", http=c).check_calibration_access()  # raises if refused
        assert c.get("/calibrations", headers={"X-API-Key": "sesame"}).json()["items"] == []  # nothing stored


def test_drive_cli_exits_2_with_one_line_for_service_and_argument_errors(capsys):
    url = f"http://127.0.0.1:{free_port()}"
    assert main(["drive", "--api", url, "--model", "m", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("handeye drive: GET /models/m: cannot reach") and url in err[0]

    assert main(["drive", "--api", url, "--model", "m", "--targets", "0"]) == 2
    assert capsys.readouterr().err.strip() == "handeye drive: targets must be at least 1, got 0"
    assert main(["drive", "--api", url, "--model", "m", "--noise-mm", "-1"]) == 2
    assert "noise_mm must be a finite number >= 0" in capsys.readouterr().err
