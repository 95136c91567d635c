"""``handeye drive --camera rendered``: the simulated cell seen through markers, in its own
process, driven over the real app (FastAPI's TestClient) from pixels: the pivot calibration, the
episodes with covariances, the weighted calibration, the MCAP of annotated frames, and a marker
out of view ending an episode with nothing sent. Small images (800 x 600); the benchmark
(benchmarks/bench_pixels.py) renders full size with a trained model."""

from __future__ import annotations

import base64
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from jsonschema.validators import validator_for
from mcap.reader import make_reader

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
from tests.conftest import register_untrained_model

RENDER = RenderSettings(width=800, height=600, fovy_deg=50.0, distortion=(-0.08, 0.02, 0.0, 0.0, 0.0))
VISION = VisionOptions(frames=2, render=RENDER)
SCHEMAS = Path(__file__).resolve().parents[2] / "data" / "foxglove_schemas"  # tests/data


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
    # The recording: one annotated JPEG per sighting, each a valid foxglove.CompressedImage.
    assert report["recording"] == str(record) and report["recorded_sightings"] >= steps_moves
    published = json.loads((SCHEMAS / "CompressedImage.json").read_text())
    validator = validator_for(published)(published)
    with record.open("rb") as f:
        images = [
            json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=["/camera/annotated"])
        ]
    assert len(images) == report["recorded_sightings"]
    assert not list(validator.iter_errors(images[0]))
    frame = cv2.imdecode(np.frombuffer(base64.b64decode(images[0]["data"]), np.uint8), cv2.IMREAD_COLOR)
    assert images[0]["format"] == "jpeg" and frame is not None and frame.shape == (600, 800, 3)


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
    with record.open("rb") as f:
        messages = [
            json.loads(m.data)
            for _, _, m in make_reader(f).iter_messages(topics=["/tf", "/handeye/sighting"])
        ]
    flanges, sightings = messages[0::2], messages[1::2]
    assert len(flanges) == len(sightings) == report["recorded_sightings"] > 0
    true_arm, misses_nominal_m = perturbed_arm(UR10, 301), []
    for flange, sighting in zip(flanges, sightings, strict=True):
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
