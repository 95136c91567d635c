"""``handeye drive --camera rendered --mode calibrate`` and ``--mode reach``: the whole cell from
pixels, planned, in the simulated cell's own process over the real app. The pivot, the planned
poses (each sampled once; a pose where the tool is not seen left out), the weighted calibration
with sigmas as its residuals allow, then targets reached through it, each verified by ``/act``
judging the tip by the camera and by the joints through the calibration. Small images (800 x
600, 2 frames a sighting); benchmarks/bench_pixels.py measures full size on hidden placements."""

from __future__ import annotations

import pytest

from services.cell.cells import VisionOptions
from services.cell.client import HandEyeClient
from services.cell.drive import drive
from services.cell.scene import RenderSettings
from tests.conftest import register_untrained_model

RENDER = RenderSettings(width=800, height=600, fovy_deg=50.0, distortion=(-0.08, 0.02, 0.0, 0.0, 0.0))
VISION = VisionOptions(frames=2, render=RENDER)


@pytest.fixture
def model_id(client) -> str:
    return register_untrained_model(
        client.app.state.sessions, {"dimension": 3, "sim": "kinematic", "tolerance_m": 0.005}
    )


def test_a_hidden_camera_is_calibrated_from_pixels_then_every_target_reached_through_it(client, model_id):
    """An unknown camera (12 deg / 6 cm off the model's), 3 targets: the calibration by the cell's
    truth within 0.1 deg / 1 mm and inside its 3 sigma, in about the plan's minimum of moves (10
    samples, a pose or two where the tool is hidden left out); every target reached and done at
    the verifying sighting (the untrained policy never moves: one move a target, the transform's)."""
    report = drive(
        "", model_id, targets=3, seed=4, touches=0, progress=False, client=HandEyeClient(http=client),
        camera="rendered", vision=VISION, mode="reach", camera_offset_deg=12.0, camera_offset_m=0.06,
    )  # fmt: skip
    assert report["tip_offset_moves"] == 10 and report["calibration_moves"] <= 16, report["calibration_moves"]
    assert report["rotation_error_deg"] < 0.1 and report["translation_error_mm"] < 1.0, report
    assert report["rotation_within_3_sigma"] and report["translation_within_3_sigma"], report
    assert report["reached_fraction"] == 1.0 and report["reach_moves_per_target"] == 1.0, report["episodes"]
    assert all(row["done"] and row["transform_moves"] == 1 for row in report["episodes"])
    assert report["unseen_poses"] == report["calibration_moves"] - report["n_samples"]
