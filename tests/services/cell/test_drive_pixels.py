"""``handeye drive --camera rendered``: the simulated cell seen through markers, in its own
process, driven over the real app (FastAPI's TestClient) from pixels: the pivot calibration, the
episodes with covariances, the weighted calibration, the MCAP for Foxglove, and a marker
out of view ending an episode with nothing sent. Small images (800 x 600); the benchmark
(benchmarks/bench_pixels.py) renders full size with a trained model."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from handeye.cli import main
from services.cell.cameras import MarkerCamera
from services.cell.cells import VisionOptions
from services.cell.client import HandEyeClient
from services.cell.drive import drive
from services.cell.episode import run_episode
from services.cell.scene import MarkerRig, RenderSettings
from services.cell.simulated import RenderedSource, SimulatedCell
from services.robot.arm_calibration import perturbed_arm, random_deltas
from services.robot.arms import UR10
from services.robot.kinematics import flange_pose
from services.spec import JobSpec
from services.task.env import home_joints_rad, target_box
from services.vision.annotate import POINT_COLOURS
from tests.conftest import register_untrained_model
from tests.services.cell.recordings import (
    assert_opens_in_foxglove,
    decoded,
    flange_and_sighting,
    read_drive_recording,
)

RENDER = RenderSettings(width=800, height=600, fovy_deg=50.0, distortion=(-0.08, 0.02, 0.0, 0.0, 0.0))
VISION = VisionOptions(frames=2, render=RENDER)


@pytest.fixture
def model_id(client) -> str:
    return register_untrained_model(
        client.app.state.sessions, {"dimension": 3, "sim": "kinematic", "tolerance_m": 0.005}
    )


def test_drive_from_pixels_pivots_drives_calibrates_and_records(client, model_id, tmp_path):
    record = tmp_path / "session.mcap"
    report = drive(
        "", model_id, targets=2, seed=1, touches=1, progress=False, client=HandEyeClient(http=client),
        camera="rendered", vision=VISION, record=record,
    )  # fmt: skip
    # The tip offsets, found by a pivot of the arm's own (its moves counted), within 1 mm of the rig's.
    assert report["tip_offset_source"] == "pivot" and report["tip_offset_moves"] == 10
    assert max(report["tip_offset_error_mm"].values()) < 1.0, report["tip_offset_error_mm"]
    episodes = report["episodes"]
    steps_moves = sum(1 + e["steps"] for e in episodes)  # home, then each step
    assert report["moves"] == report["tip_offset_moves"] + steps_moves + 2 * report["touches"]
    # Every sighting went with its covariances, and so did every sample: the fit weighs them.
    assert report["vision_sigma_mm"]["target_along"] > report["vision_sigma_mm"]["target_across"]
    assert report["calibration_weighted"] is True and isinstance(report["calibration_id"], str)
    assert report["rotation_error_deg"] < 0.5 and report["translation_error_mm"] < 10, report
    # The recording: every sighting for Foxglove's panels, 0 schema errors, the tf tree whole.
    assert report["recording"] == str(record) and report["recorded_sightings"] >= steps_moves
    recording = read_drive_recording(record)
    assert_opens_in_foxglove(recording, images=True, truth=True)
    images = recording.messages["/camera/image"]
    assert len(images) == len(recording.messages["/handeye/sighting"]) == report["recorded_sightings"]
    # The intrinsics, as Foxglove names the lens: the rendered camera's own.
    calibration = recording.messages["/camera/calibration"][0][1]
    K = RENDER.intrinsics.camera_matrix
    assert calibration["K"] == K.ravel().tolist() and calibration["R"] == np.eye(3).ravel().tolist()
    assert calibration["P"] == np.hstack([K, np.zeros((3, 1))]).ravel().tolist()
    assert calibration["distortion_model"] == "plumb_bob" and calibration["D"] == list(RENDER.distortion)
    assert (calibration["width"], calibration["height"]) == (800, 600)
    # The raw frames: the camera's, their markers where the annotations outline them, nothing drawn.
    offsets_px = [_raw_frame_under_its_annotations(recording, t, decoded(image)) for t, image in images[::3]]
    offset_px = np.concatenate(offsets_px)
    assert np.abs(offset_px).max() < 2.5, np.abs(offset_px).max()  # each outline is a marker found there
    # Foxglove's pixels are OpenCV's + 0.5: OpenCV's detector finds the corners 0.5 px up and left of them
    assert np.abs(offset_px.mean(axis=0)).max() < 0.15, offset_px.mean(axis=0)


def _raw_frame_under_its_annotations(recording, t_ns: int, raw: np.ndarray) -> np.ndarray:
    """Check that the raw frame carries none of the annotated copy's ink (the points' green and
    yellow) and that its markers are those the annotations label; return each outlined corner's
    offset (px, OpenCV's) from the nearest marker OpenCV's own detector finds in the raw frame,
    the outline taken back to OpenCV's pixels."""
    annotated = decoded(recording.at("/camera/annotated", t_ns)[0])
    assert raw.shape == annotated.shape == (600, 800, 3)

    def ink(image: np.ndarray) -> int:  # pixels within 60 grey levels of a point's colour on every channel
        near = [cv2.inRange(image, np.clip(np.subtract(c, 59), 0, 255), np.clip(np.add(c, 59), 0, 255))
                for c in POINT_COLOURS.values()]  # fmt: skip
        return sum(cv2.countNonZero(n) for n in near)

    assert ink(raw) == 0 < 100 < ink(annotated)
    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))
    corners, ids, _ = detector.detectMarkers(cv2.cvtColor(raw, cv2.COLOR_BGR2GRAY))
    found = {int(i): c.reshape(4, 2) for c, i in zip(corners, ids.ravel(), strict=True)}
    (annotations,) = recording.at("/camera/annotations", t_ns)
    labels = sorted(int(t["text"]) for t in annotations["texts"] if t["text"].isdigit())
    assert labels == sorted(found) and len(annotations["points"]) == len(found) > 0
    offsets = []
    for outline in annotations["points"]:
        outline_px = np.array([[p["x"], p["y"]] for p in outline["points"]]) - 0.5
        nearest = min(found.values(), key=lambda c: float(np.abs(c - outline_px).max()))
        offsets.append(nearest - outline_px)
    return np.concatenate(offsets)


def test_an_arm_with_its_own_kinematics_pivots_and_records_on_them(client, model_id, tmp_path):
    """A cell whose arm is off its nominal DH, its kinematics sent: the pivot solves its poses and
    flange poses on that arm, and the recording's base -> flange is that arm's, not the nominal
    one's (which would be millimetres off)."""
    record = tmp_path / "session.mcap"
    report = drive(
        "", model_id, targets=1, seed=2, touches=0, progress=False, client=HandEyeClient(http=client),
        camera="rendered", vision=VISION, record=record, kinematics={"deltas": random_deltas(301)},
        sim_arm_error=301,
    )  # fmt: skip
    assert report["tip_offset_source"] == "pivot"
    assert max(report["tip_offset_error_mm"].values()) < 1.0, report["tip_offset_error_mm"]
    pairs = flange_and_sighting(read_drive_recording(record))
    assert len(pairs) == report["recorded_sightings"] > 0
    true_arm, misses_nominal_m = perturbed_arm(UR10, 301), []
    for flange, sighting in pairs:
        recorded_m = np.array([flange["translation"][k] for k in "xyz"])
        np.testing.assert_allclose(
            recorded_m, flange_pose(sighting["joints_rad"], true_arm)[:3, 3], atol=1e-9
        )
        misses_nominal_m.append(np.linalg.norm(recorded_m - flange_pose(sighting["joints_rad"])[:3, 3]))
    assert min(misses_nominal_m) > 1e-4


def test_a_marker_out_of_view_ends_the_episode_with_nothing_sent(client, model_id):
    spec = JobSpec.model_validate({"dimension": 3})
    camera_pose = spec.camera.pose()
    lo, hi = target_box(spec)
    rig = MarkerRig.facing(camera_pose, (lo + hi) / 2)
    home = home_joints_rad(spec)
    with SimulatedCell(camera_pose, q_start_rad=home, rig=rig, render=RENDER) as cell:
        camera = MarkerCamera(RenderedSource(cell), rig.setup.with_tip_offsets(cell.tip_offsets()))
        cell.place_target((lo + hi) / 2 + np.array([0.0, 0.0, 3.0]))  # 3 m up: out of the image
        episode = run_episode(HandEyeClient(http=client), model_id, cell, camera, home, 16)
    assert episode.unseen is not None and "the target's markers [0, 1]" in episode.unseen
    assert episode.act_latency_ms == [] and episode.samples == [] and episode.moves == 0


def test_vision_check_writes_the_annotated_frame_and_the_points(tmp_path, capsys):
    out = tmp_path / "check.png"
    assert main(["vision", "check", "--camera", "rendered", "--image-size", "800x600", "--fov-deg", "50",
                 "--frames", "2", "--out", str(out)]) == 0  # fmt: skip
    answer = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    written = cv2.imread(str(out))
    assert written is not None and written.shape == (600, 800, 3)
    assert answer["target"]["markers"] == [0, 1] and answer["tip"]["markers"] == [2, 3]
    assert answer["target"]["sigma_along_mm"] > answer["target"]["sigma_across_mm"]
    # Without a tip offset the tool's two markers cannot agree on one tip, and the answer says so.
    assert "no --tip-offset" in answer["tip_warning"] and answer["tip"]["sigma_along_mm"] > 100


def test_the_camera_flags_name_what_is_wrong(capsys):
    for argv, complaint in (
        (["--camera", "opencv:0"], "--camera opencv:0 is a real camera, which cannot see the simulated arm"),
        (["--camera", "rendered", "--robot", "ur-rtde:10.0.0.2"], "a real robot needs a real camera"),
        (["--robot", "kuka"], "--robot must be one of"),
        (["--camera", "rendered", "--image-size", "big"], "--image-size must be WIDTHxHEIGHT"),
        (["--camera", "rendered", "--markers", "nope.yaml"], "--markers nope.yaml: no such file"),
    ):
        assert main(["drive", "--api", "http://127.0.0.1:9", "--model", "m", "--quiet", *argv]) == 2
        err = capsys.readouterr().err.strip()
        assert complaint in err and len(err.splitlines()) == 1, err


def test_recorded_frames_replay_offline_for_a_check_and_a_hand_pivot(tmp_path, capsys):
    """The real-camera path without a camera: frames a rendered cell took, written as files, read
    back by `--camera files:GLOB` with the markers and intrinsics files a user would write. The
    pivot's frames were taken with the tool turned about its tip, as by hand in a divot."""
    from services.cell.tip_offset import pivot_orientations
    from services.robot import kinematics

    spec = JobSpec.model_validate({"dimension": 3})
    camera_pose = spec.camera.pose()
    lo, hi = target_box(spec)
    centre = (lo + hi) / 2
    rig = MarkerRig.facing(camera_pose, centre)
    q = home_joints_rad(spec)
    frames = tmp_path / "pivot"
    frames.mkdir()
    with SimulatedCell(camera_pose, q_start_rad=q, rig=rig, render=RENDER) as cell:
        cell.place_target(centre + np.array([0.03, 0.02, -0.04]))
        for i, R_base_tool in enumerate(pivot_orientations()):
            q = kinematics.ik(centre, q, R_base_tool=R_base_tool)
            cell.movej(q)
            cv2.imwrite(str(frames / f"pose_{i:02d}.png"), cell.grab_image())
        truth = cell.tip_offsets()
    markers, intrinsics, tip = tmp_path / "markers.yaml", tmp_path / "camera.yaml", tmp_path / "tip.yaml"
    rig.setup.save(markers)
    RENDER.intrinsics.save(intrinsics, "ros")
    common = ["--markers", str(markers), "--intrinsics", str(intrinsics), "--frames", "1"]
    assert (
        main(["vision", "tip-offset", "--camera", f"files:{frames}/pose_*.png", *common, "--out", str(tip)])
        == 0
    )
    answer = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert answer["moves"] == 0 and answer["tip_offset_error_mm"] is None  # no robot, no truth
    for marker_id, offset in answer["tip_offsets_marker_m"].items():
        assert np.linalg.norm(np.array(offset) - truth[int(marker_id)]) < 1e-3
    out = tmp_path / "check.png"
    argv = ["vision", "check", "--camera", f"files:{frames}/pose_00.png", *common, "--tip-offset", str(tip)]
    assert main([*argv, "--out", str(out)]) == 0
    check = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert check["tip"]["markers"] == [2, 3] and cv2.imread(str(out)) is not None
