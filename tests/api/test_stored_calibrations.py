"""What a stored calibration (``/calibrations``) is used for, through the real app: its ROS exports
(easy_handeye2's file, static_transform_publisher's arguments) and ``/predict`` through it. The
migration that made its table is tested with data in tests/services/registry/test_migrations.py."""

from __future__ import annotations

import shlex

import numpy as np
import yaml
from scipy.spatial.transform import Rotation

from services.calibration import camera_root
from services.robot import kinematics
from services.robot.arm_calibration import perturbed_arm, random_deltas
from services.robot.arms import UR10, arm
from services.task.camera import CameraPose, quaternion_from_R
from tests.api.calibration_cells import (
    BOX_HI_M,
    BOX_LO_M,
    T_of,
    cell_samples,
    field_errors,
    post,
    true_camera,
)
from tests.conftest import register_untrained_model

# -- exports -----------------------------------------------------------------------------------------


def test_easy_handeye_export_is_the_file_easy_handeye2_saves(client):
    record = post(client, cell_samples(true_camera(), seed=10)).json()
    r = client.get(f"/calibrations/{record['id']}?format=easy_handeye")
    assert r.status_code == 200 and r.headers["content-type"].startswith("application/yaml")
    assert r.headers["content-disposition"] == f'attachment; filename="handeye_rl_{record["id"]}.calib"'
    assert "camera's pose in the robot base frame" in r.text  # the comment says which way it goes
    calib = yaml.safe_load(r.text)
    assert set(calib) == {"parameters", "transform"}
    assert calib["parameters"] == {
        "name": f"handeye_rl_{record['id']}",
        "calibration_type": "eye_on_base",
        "robot_base_frame": "base",
        "robot_effector_frame": "tool0",
        "tracking_base_frame": "camera_color_optical_frame",
        "tracking_marker_frame": "needle_tip",
        "freehand_robot_movement": False,
        "move_group_namespace": "/",
        "move_group": "manipulator",
    }
    t, q = calib["transform"]["translation"], calib["transform"]["rotation"]
    assert [t["x"], t["y"], t["z"]] == record["position_m"]
    w, x, y, z = record["quaternion_wxyz"]
    assert [q["x"], q["y"], q["z"], q["w"]] == [x, y, z, w]
    R = CameraPose.from_quaternion([0, 0, 0], [q["w"], q["x"], q["y"], q["z"]]).R_base_cam
    assert np.allclose(R, T_of(record)[:3, :3], atol=1e-12)

    named = client.get(
        f"/calibrations/{record['id']}?format=easy_handeye&robot_base_frame=ur/base&name=cell-3"
        "&tracking_base_frame=zed_left_camera_optical_frame&robot_effector_frame=flange"
    )
    params = yaml.safe_load(named.text)["parameters"]
    assert params["robot_base_frame"] == "ur/base" and params["name"] == "cell-3"
    assert params["tracking_base_frame"] == "zed_left_camera_optical_frame"
    assert params["robot_effector_frame"] == "flange"


def test_ros2_export_is_static_transform_publisher_arguments(client):
    record = post(client, cell_samples(true_camera(), seed=11)).json()
    r = client.get(f"/calibrations/{record['id']}?format=ros2&tracking_base_frame=cam_optical")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    args = shlex.split(r.text)
    named = dict(zip(args[::2], args[1::2], strict=True))
    assert list(named) == [
        "--x",
        "--y",
        "--z",
        "--qx",
        "--qy",
        "--qz",
        "--qw",
        "--frame-id",
        "--child-frame-id",
    ]
    assert [float(named[k]) for k in ("--x", "--y", "--z")] == record["position_m"]
    w, x, y, z = record["quaternion_wxyz"]
    assert [float(named[k]) for k in ("--qx", "--qy", "--qz", "--qw")] == [x, y, z, w]
    assert named["--frame-id"] == "base" and named["--child-frame-id"] == "cam_optical"


def test_bad_frame_names_and_formats_are_422s(client):
    calibration_id = post(client, cell_samples(true_camera(), seed=12, n=12)).json()["id"]
    path = f"/calibrations/{calibration_id}"
    errors = field_errors(
        client.get(f"{path}?format=easy_handeye&robot_base_frame=/base&tracking_base_frame=my cam")
    )
    assert (
        "leading '/'" in errors["robot_base_frame"]
        and "not a ROS frame name" in errors["tracking_base_frame"]
    )
    errors = field_errors(client.get(f"{path}?format=ros2&tracking_marker_frame=1tip"))
    assert "not a ROS frame name" in errors["tracking_marker_frame"]
    assert "name" in field_errors(client.get(f"{path}?format=easy_handeye&name=../../etc/passwd"))
    assert "format" in field_errors(client.get(f"{path}?format=urdf"))
    assert client.get("/calibrations/" + "0" * 32 + "?format=ros2").status_code == 404


def _exported(text: str) -> tuple[np.ndarray, str, str]:
    """static_transform_publisher's arguments as the transform they publish and its two frames."""
    args = shlex.split(text)
    named = dict(zip(args[::2], args[1::2], strict=True))
    x, y, z, qx, qy, qz, qw = (float(named[f"--{k}"]) for k in ("x", "y", "z", "qx", "qy", "qz", "qw"))
    T = np.eye(4)
    T[:3, :3] = CameraPose.from_quaternion([0, 0, 0], [qw, qx, qy, qz]).R_base_cam
    T[:3, 3] = [x, y, z]
    return T, named["--frame-id"], named["--child-frame-id"]


# realsense-ros's camera_link -> camera_color_optical_frame on a D435-like camera: the turn from body
# to optical axes after the colour sensor's pose, 15 mm beside the depth sensor and turned a little.
T_LINK_OPTICAL = np.eye(4)
T_LINK_OPTICAL[:3, :3] = (
    np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]])
    @ Rotation.from_euler("xyz", [0.3, -0.5, 0.2], degrees=True).as_matrix()
)
T_LINK_OPTICAL[:3, 3] = [0.0003, 0.0148, 0.0002]


def test_ros2_export_to_the_drivers_root_frame_composes_to_the_calibration(client):
    record = post(client, cell_samples(true_camera(), seed=13)).json()
    T_link_optical = T_LINK_OPTICAL
    numbers = camera_root.DriverTransform(T_link_optical).xyz_quaternion()
    path = f"/calibrations/{record['id']}?format=ros2&camera_root_frame=camera_link"
    forms = {
        "x,y,z,qx,qy,qz,qw": ",".join(map(repr, numbers)),
        "4 x 4": ",".join(map(repr, T_link_optical.ravel().tolist())),
    }
    for form, text in forms.items():
        r = client.get(f"{path}&root_to_optical={text}")
        assert r.status_code == 200, r.text
        T_base_link, parent, child = _exported(r.text)
        assert (parent, child) == ("base", "camera_link"), form
        assert np.abs(T_base_link @ T_link_optical - T_of(record)).max() < 1e-9, form

    yaml_text = client.get(
        f"/calibrations/{record['id']}?format=easy_handeye&camera_root_frame=camera_link"
        f"&root_to_optical={forms['4 x 4']}&robot_effector_frame=flange"
    ).text
    calib = yaml.safe_load(yaml_text)
    assert calib["parameters"]["tracking_base_frame"] == "camera_link"  # what publish.launch.py publishes
    assert calib["parameters"]["robot_effector_frame"] == "flange"
    t = calib["transform"]["translation"]
    assert [t["x"], t["y"], t["z"]] == T_base_link[:3, 3].tolist()
    assert "# camera_link -> camera_color_optical_frame is the driver's own" in yaml_text
    default = client.get(f"/calibrations/{record['id']}?format=ros2").text
    assert _exported(default)[2] == "camera_color_optical_frame"  # without the parameters, as before


def test_a_drivers_transform_that_is_none_or_alone_is_a_422_naming_it(client):
    path = (
        f"/calibrations/{post(client, cell_samples(true_camera(), seed=14, n=12)).json()['id']}?format=ros2"
    )
    assert (
        "needs root_to_optical"
        in field_errors(client.get(f"{path}&camera_root_frame=camera_link"))["root_to_optical"]
    )
    assert (
        "needs camera_root_frame"
        in field_errors(client.get(f"{path}&root_to_optical=0,0,0,0,0,0,1"))["camera_root_frame"]
    )
    refused = {
        "1,2,3": "must be x,y,z,qx,qy,qz,qw",
        "2,0,0,0,0,2,0,0,0,0,2,0,0,0,0,1": "is not rigid",
        "0,0,0,0,0,0,2": "unit quaternion",
    }
    for numbers, says in refused.items():
        errors = field_errors(client.get(f"{path}&camera_root_frame=camera_link&root_to_optical={numbers}"))
        assert says in errors["root_to_optical"]
    same = field_errors(
        client.get(f"{path}&camera_root_frame=camera_color_optical_frame&root_to_optical=0,0,0,0,0,0,1")
    )
    assert "are both 'camera_color_optical_frame'" in same["camera_root_frame"]
    bad = field_errors(client.get(f"{path}&camera_root_frame=/camera_link&root_to_optical=0,0,0,0,0,0,1"))
    assert "leading '/'" in bad["camera_root_frame"]


# -- /predict through a stored calibration ------------------------------------------------------------


def test_predict_transform_through_a_client_calibration(client):
    model_id = register_untrained_model(client.app.state.sessions, {"dimension": 3, "sim": "kinematic"})
    camera = true_camera()
    calibration_id = post(client, cell_samples(camera, seed=13), model_id=model_id).json()["id"]
    rng = np.random.default_rng(14)
    targets_base_m = rng.uniform(BOX_LO_M, BOX_HI_M, (5, 3))
    targets_cam_m = [camera.to_camera(p) for p in targets_base_m]

    for target_base_m, target_cam_m in zip(targets_base_m, targets_cam_m, strict=True):
        r = client.get(
            "/predict",
            params={
                "model_id": model_id,
                "mode": "transform",
                "calibration_id": calibration_id,
                "target": ",".join(repr(float(v)) for v in target_cam_m),
            },
        )
        assert r.status_code == 200, r.text
        out = r.json()
        tip_m = kinematics.fk(out["joint_goals_rad"])[0]
        assert np.linalg.norm(tip_m - target_base_m) < 2e-3  # by the test's own truth
        assert out["reached"] is None and out["final_error_m"] is None and "no ground truth" in out["detail"]
        assert (
            np.allclose(out["target_base_m"], out["goal_base_m"])
            and np.linalg.norm(np.array(out["tip_base_m"]) - out["goal_base_m"]) < 1e-3
        )

    batch = {
        "model_id": model_id,
        "mode": "transform",
        "calibration_id": calibration_id,
        "targets_cam_m": [p.tolist() for p in targets_cam_m],
    }
    results = client.post("/predict", json=batch).json()["results"]
    assert len(results) == 5 and all(r["final_error_m"] is None for r in results)
    # With the true camera as a placement the simulator judges the touches.
    placement = {
        "position_m": camera.position_m.tolist(),
        "quaternion_wxyz": quaternion_from_R(camera.R_base_cam).tolist(),
    }
    judged = client.post("/predict", json={**batch, "camera": placement}).json()["results"]
    assert all(r["reached"] is True and r["final_error_m"] < 2e-3 for r in judged), judged

    target = ",".join(repr(float(v)) for v in targets_cam_m[0])
    policy = {"model_id": model_id, "target": target, "calibration_id": calibration_id}
    errors = field_errors(client.get("/predict", params=policy))
    assert "for mode=transform" in errors["calibration_id"]
    errors = field_errors(client.post("/predict", json={**batch, "calibration_id": "0" * 32}))
    assert "no calibration with id" in errors["calibration_id"]
    # Without calibration_id, transform mode still wants the model's own calibration (it has none).
    assert client.get(f"/predict?model_id={model_id}&target={target}&mode=transform").status_code == 409


def test_predict_through_a_calibration_solves_on_the_arm_it_was_fitted_on(client):
    """A cell whose arm is off its nominal DH, calibrated with its kinematics: the joint goals put
    that arm's tip on the goal (IK on the calibrated arm, not the model's nominal one, which would
    miss by the arm's error), and the answer says which kinematics it solved on."""
    model_id = register_untrained_model(client.app.state.sessions, {"dimension": 3, "sim": "kinematic"})
    true_arm, camera = perturbed_arm(UR10, 301), true_camera()
    samples = cell_samples(camera, seed=15, arm=true_arm)
    fitted = post(client, samples, model_id=model_id, kinematics={"deltas": random_deltas(301)}).json()
    targets_base_m = np.random.default_rng(16).uniform(BOX_LO_M, BOX_HI_M, (5, 3))
    batch = {
        "model_id": model_id,
        "mode": "transform",
        "calibration_id": fitted["id"],
        "targets_cam_m": [camera.to_camera(p).tolist() for p in targets_base_m],
    }
    results = client.post("/predict", json=batch).json()["results"]
    nominal_misses_m = []
    for r, target_base_m in zip(results, targets_base_m, strict=True):
        tip_m = kinematics.fk(r["joint_goals_rad"], arm=true_arm)[0]
        assert np.linalg.norm(tip_m - r["goal_base_m"]) < 1e-5, r  # the calibrated IK's own precision
        assert np.linalg.norm(tip_m - target_base_m) < 2e-3  # the fit's error, by the test's truth
        assert np.linalg.norm(np.array(r["tip_base_m"]) - r["goal_base_m"]) < 1e-3
        assert r["kinematics"] != "nominal DH"
        nominal_misses_m.append(np.linalg.norm(kinematics.fk(r["joint_goals_rad"])[0] - r["goal_base_m"]))
    assert max(nominal_misses_m) > 5e-4  # the nominal arm would have put the tip elsewhere

    # A calibration of another arm cannot be solved on this model's: a 422 naming both.
    other = post(client, cell_samples(camera, seed=17, arm=arm("ur10e")), robot="ur10e").json()
    errors = field_errors(client.post("/predict", json={**batch, "calibration_id": other["id"]}))
    assert "UR10e" in errors["calibration_id"] and "UR10 " in errors["calibration_id"], errors


# -- the paths under /calibrations ---------------------------------------------------------------


def test_plan_is_no_calibration_id(client):
    """Issue 35, 6: ``/{calibration_id}`` matched "plan", so OPTIONS /calibrations/plan allowed GET
    (schemathesis ST205) and GET was a 404 for a calibration named 'plan'. Only POST is served
    there; every other segment is still an id, whose 404 names it."""
    for method in ("OPTIONS", "GET", "PUT"):
        r = client.request(method, "/calibrations/plan")
        assert (r.status_code, r.headers.get("allow")) == (405, "POST"), (method, r.text)
    calibration_id = post(client, cell_samples(true_camera(), seed=12, n=12)).json()["id"]
    assert client.get(f"/calibrations/{calibration_id}").status_code == 200
    assert client.options(f"/calibrations/{calibration_id}").headers["allow"] == "GET"
    assert client.options(f"/calibrations/{calibration_id}/check").headers["allow"] == "POST"
    r = client.get("/calibrations/planned")
    assert r.status_code == 404 and "no calibration with id 'planned'" in r.json()["detail"]
    assert client.options("/calibrations").headers["allow"] == "GET, POST"
