"""``handeye drive --record`` with the point camera in every mode, through the CLI over the real app
(FastAPI's TestClient in the HTTP client's place): each writes a recording that Foxglove opens with
0 schema errors, the camera chained to ``base`` at every sighting, the estimate converging to the
stored calibration and the truth beside it; the rendered camera through a planned calibration; the
intrinsics as Foxglove's lens models. The rendered episodes' recording (the raw image under its
annotations) is tested with its session in test_drive_pixels.py."""

from __future__ import annotations

import functools
import json

import numpy as np
import pytest

from handeye.cli import main
from services.calibration.fit import pose_errors
from services.cell import drive as drive_module
from services.cell.client import HandEyeClient
from services.cell.planned import CalibrationGoal
from services.cell.sighting_messages import intrinsics_calibration
from services.robot.kinematics import TOOL_OFFSET_M
from services.task.camera import CameraPose
from services.vision.intrinsics import Intrinsics
from tests.conftest import register_untrained_model
from tests.foxglove import published, validator
from tests.services.cell.recordings import T_in_base, assert_opens_in_foxglove, read_drive_recording
from tests.services.cell.test_drive_pixels import VISION

# Each mode's session, small: an untrained 3-D model (a 5 mm one, whose done allows for the noise),
# 2 targets, a planned calibration to a loose goal in a few moves.
COMMON = ["--targets", "2", "--touches", "2", "--noise-mm", "0.5", "--seed", "4", "--camera-offset-deg",
          "8", "--camera-offset-m", "0.04", "--sigma-deg", "1.0", "--sigma-mm", "10", "--max-moves", "8",
          "--quiet"]  # fmt: skip
PHASES = {
    "episodes": {"episodes", "touch"},
    "calibrate": {"calibration", "touch"},
    "reach": {"calibration", "reach"},
}


@pytest.mark.parametrize("mode", ["episodes", "calibrate", "reach"])
def test_the_point_camera_records_every_mode(mode, client, tmp_path, monkeypatch, capsys):
    model_id = register_untrained_model(
        client.app.state.sessions, {"dimension": 3, "sim": "kinematic", "tolerance_m": 0.005}
    )
    monkeypatch.setattr(
        drive_module, "drive", functools.partial(drive_module.drive, client=HandEyeClient(http=client))
    )
    record = tmp_path / "session.mcap"
    argv = ["drive", "--api", "http://testserver", "--model", model_id, "--mode", mode,
            "--record", str(record)]  # fmt: skip
    assert main([*argv, *COMMON]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["recording"] == str(record)

    recording = read_drive_recording(record)
    assert_opens_in_foxglove(recording, images=False, truth=True)
    sightings = [m for _, m in recording.messages["/handeye/sighting"]]
    assert len(sightings) == report["recorded_sightings"] > 0
    assert {s["phase"] for s in sightings} == PHASES[mode]
    assert recording.metadata["handeye"] == {"model_id": model_id, "mode": mode}
    # The point camera's sightings: its two points, no covariances and no markers.
    assert all(s["tip_cov_cam_mm2"] is None and s["target_markers"] == [] for s in sightings)
    acted = [s for s in sightings if s["episode"] is not None]
    assert all(isinstance(s["step"], int) for s in acted)  # an episode's sightings, with /act's answers
    assert any(s["done"] is not None for s in acted) == (mode != "calibrate")
    for t_ns, scene in recording.messages["/markers"]:
        assert sorted(e["id"] for e in scene["entities"]) == ["seen_target", "seen_tip"]
        (sighting,) = recording.at("/handeye/sighting", t_ns)
        (tip,) = [e for e in scene["entities"] if e["id"] == "seen_tip"]
        position = tip["spheres"][0]["pose"]["position"]
        assert tip["frame_id"] == "camera" and [position[k] for k in "xyz"] == sighting["tip_cam_m"]

    # base -> camera: the nominal camera, the fits of the samples, then the stored calibration.
    estimates = [m for _, m in recording.messages["/handeye/calibration"]]
    assert estimates[0]["source"] == "nominal" and "fit" in {e["source"] for e in estimates}
    final = estimates[-1]
    assert final["source"] == "calibration" and final["calibration_id"] == report["calibration_id"]
    stored = np.asarray(client.get(f"/calibrations/{report['calibration_id']}").json()["T_base_cam"])
    last_t = recording.messages["/tf"][-1][0]
    tree = recording.frames_at(last_t)
    np.testing.assert_allclose(T_in_base(tree, "camera"), stored, atol=1e-9)
    # The truth beside it: the hidden camera, which the estimate's recorded errors are measured against.
    nominal = client.get(f"/models/{model_id}").json()["camera_pose_base"]
    hidden = CameraPose.from_quaternion(nominal["position_m"], nominal["quaternion_wxyz"]).moved(
        report["camera_rotation_deg"], report["camera_shift_m"]
    )
    np.testing.assert_allclose(T_in_base(tree, "camera_truth"), hidden.T_base_cam, atol=1e-9)
    errors = pose_errors(T_in_base(tree, "camera"), T_in_base(tree, "camera_truth"))
    np.testing.assert_allclose([final["rotation_error_deg"], final["translation_error_mm"]], errors)
    assert final["rotation_error_deg"] < min(0.5, estimates[0]["rotation_error_deg"]), estimates
    # Through the calibration the seen tip lands on the arm's tip (flange -> tip: the tool offset),
    # as the 3-D panel shows them, at every sighting made since.
    t_stored = recording.messages["/handeye/calibration"][-1][0]
    misses_mm = []
    for t_ns, sighting in recording.messages["/handeye/sighting"]:
        if t_ns > t_stored:
            frames = recording.frames_at(t_ns)
            T_base_flange = T_in_base(frames, "flange")
            tip_base_m = T_in_base(frames, "tip")[:3, 3]
            np.testing.assert_allclose(
                tip_base_m, T_base_flange[:3, :3] @ TOOL_OFFSET_M + T_base_flange[:3, 3]
            )
            seen_base_m = T_in_base(frames, "camera") @ [*sighting["tip_cam_m"], 1.0]
            misses_mm.append(float(np.linalg.norm(seen_base_m[:3] - tip_base_m) * 1e3))
    assert misses_mm and max(misses_mm) < 5.0, misses_mm


def test_the_rendered_camera_records_a_planned_calibration(client, tmp_path):
    """A marker camera through ``--mode calibrate``: the planned moves' sightings (the samples with
    their covariances) and the touch's, each with its image, annotations and intrinsics."""
    model_id = register_untrained_model(
        client.app.state.sessions, {"dimension": 3, "sim": "kinematic", "tolerance_m": 0.005}
    )
    record = tmp_path / "session.mcap"
    report = drive_module.drive(
        "", model_id, targets=1, seed=1, touches=1, progress=False, client=HandEyeClient(http=client),
        camera="rendered", vision=VISION, record=record, mode="calibrate", goal=CalibrationGoal(1.0, 10.0, 4),
    )  # fmt: skip
    recording = read_drive_recording(record)
    assert_opens_in_foxglove(recording, images=True, truth=True)
    sightings = [m for _, m in recording.messages["/handeye/sighting"]]
    assert [s["phase"] for s in sightings] == ["calibration"] * report["calibration_moves"] + ["touch"] * 2
    assert all(len(s["tip_cov_cam_mm2"]) == 9 and s["tip_markers"] for s in sightings)
    assert len(recording.messages["/camera/image"]) == len(sightings) == report["recorded_sightings"]
    estimates = [(m["source"], m["samples"]) for _, m in recording.messages["/handeye/calibration"]]
    assert estimates == [("nominal", 0), ("fit", 4), ("calibration", 4)]


RATIONAL = [0.1, -0.2, 0.0, 0.0, 0.03, 0.1, 0.2, 0.3]


@pytest.mark.parametrize(
    ("lens", "distortion", "model", "D"),
    [
        ("pinhole", [0.1, -0.2, 0.001, 0.002], "plumb_bob", [0.1, -0.2, 0.001, 0.002, 0.0]),  # k3 0
        ("pinhole", [0.1, -0.2, 0.001, 0.002, 0.03], "plumb_bob", [0.1, -0.2, 0.001, 0.002, 0.03]),
        ("pinhole", RATIONAL, "rational_polynomial", RATIONAL),
        ("pinhole", [*RATIONAL, 1e-3, 0.0, 0.0, 0.0, 0.0, 0.0], "rational_polynomial", RATIONAL),  # no prism
        ("fisheye", [0.01, -0.02, 0.003, -0.004], "kannala_brandt", [0.01, -0.02, 0.003, -0.004]),
    ],
)  # fmt: skip
def test_the_intrinsics_are_the_lens_foxglove_draws(lens, distortion, model, D):
    K = [[900.0, 0.0, 639.5], [0.0, 905.0, 479.5], [0.0, 0.0, 1.0]]
    message = intrinsics_calibration(
        7, "camera", Intrinsics(np.array(K), np.array(distortion), 1280, 960, lens)
    )
    assert not list(validator(published("foxglove.CameraCalibration")).iter_errors(message))
    assert message["distortion_model"] == model and message["D"] == D
    assert message["K"] == sum(K, []) and message["P"] == [*K[0], 0.0, *K[1], 0.0, *K[2], 0.0]
    assert (message["width"], message["height"], message["frame_id"]) == (1280, 960, "camera")
