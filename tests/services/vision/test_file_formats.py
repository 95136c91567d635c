"""The vision's files: intrinsics in OpenCV's FileStorage YAML and ROS camera_info YAML, and the
marker setup, each read back as written and refused with the file's name and what is wrong."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from services.vision.intrinsics import Intrinsics, IntrinsicsError
from services.vision.markers import MarkerError
from services.vision.pivot import PivotError
from services.vision.pivot_bundle import load_tip_offsets
from services.vision.setup import MarkerSetup, MarkerSpec

CAMERA = Intrinsics.pinhole(1159.1, 1158.7, 641.3, 478.9, 1280, 960, [-0.1, 0.05, 0.001, -0.0005, 0.01])


@pytest.mark.parametrize("form", ["opencv", "ros"])
def test_intrinsics_round_trip(tmp_path: Path, form: str):
    path = tmp_path / f"{form}.yaml"
    CAMERA.save(path, "opencv" if form == "opencv" else "ros")
    back = Intrinsics.load(path)
    np.testing.assert_allclose(back.camera_matrix, CAMERA.camera_matrix, rtol=0, atol=1e-12)
    np.testing.assert_allclose(back.distortion, CAMERA.distortion, rtol=0, atol=1e-15)
    assert back.size == (1280, 960)


def test_the_opencv_file_is_opencvs_own(tmp_path: Path):
    path = tmp_path / "camera.yaml"
    CAMERA.save(path, "opencv")
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    np.testing.assert_allclose(storage.getNode("camera_matrix").mat(), CAMERA.camera_matrix)
    assert int(storage.getNode("image_width").real()) == 1280
    storage.release()


def test_the_ros_file_has_camera_infos_fields(tmp_path: Path):
    path = tmp_path / "camera.yaml"
    CAMERA.save(path, "ros", camera_name="cell_camera")
    document = yaml.safe_load(path.read_text())
    assert document["camera_name"] == "cell_camera" and document["distortion_model"] == "plumb_bob"
    assert document["projection_matrix"]["cols"] == 4 and document["rectification_matrix"]["rows"] == 3
    assert document["camera_matrix"]["data"][2] == pytest.approx(641.3)


def test_projection_and_undistortion_invert_each_other():
    p_cam_m = np.array([[0.3, -0.2, 1.5], [-0.45, 0.33, 1.2], [0.0, 0.0, 2.0]])
    uv = CAMERA.project(p_cam_m)
    np.testing.assert_allclose(CAMERA.normalised(uv), p_cam_m[:, :2] / p_cam_m[:, 2:], atol=1e-12)


@pytest.mark.parametrize(
    ("text", "complaint"),
    [
        ("image_width: 640\n", "missing camera_matrix, image_height"),
        (
            "camera_matrix: {rows: 3, cols: 3, data: [1, 0, 0]}\nimage_width: 4\nimage_height: 4\n",
            "3 numbers for 3 x 3",
        ),
        (
            "camera_matrix: {rows: 3, cols: 3, data: [-5, 0, 1, 0, 5, 1, 0, 0, 1]}\n"
            "image_width: 4\nimage_height: 4\n",
            "fx, fy > 0",
        ),
        ("[1, 2]\n", "expected a mapping"),
        ("camera_matrix: [\n", "is not YAML"),
    ],
)
def test_a_bad_intrinsics_file_is_named_with_what_is_wrong(tmp_path: Path, text: str, complaint: str):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(IntrinsicsError, match=complaint) as raised:
        Intrinsics.load(path)
    assert str(path) in str(raised.value)


def test_a_marker_setup_round_trips_and_takes_one_marker_or_a_list(tmp_path: Path):
    setup = MarkerSetup((MarkerSpec(0, 0.06, (0.1, 0.2, 0.0)), MarkerSpec(1, 0.06)), (MarkerSpec(7, 0.05),))
    path = tmp_path / "markers.yaml"
    setup.save(path)
    assert MarkerSetup.load(path) == setup
    path.write_text(
        "dictionary: DICT_APRILTAG_36h11\ntarget: {id: 3, side_m: 0.08}\ntool: {id: 4, side_m: 0.08}\n"
    )
    single = MarkerSetup.load(path)
    assert single.sides_m == {3: 0.08, 4: 0.08} and single.dictionary == "DICT_APRILTAG_36h11"
    with_tip = single.with_tip_offsets({4: np.array([0.0, -0.1, -0.12])}, {4: np.array([2e-4, 1e-4, 5e-5])})
    assert with_tip.tool[0].offset_m == (0.0, -0.1, -0.12)
    assert with_tip.tool[0].offset_sigma_m == (2e-4, 1e-4, 5e-5)
    with_tip.save(path)
    assert MarkerSetup.load(path) == with_tip
    with pytest.raises(MarkerError, match=r"no tip offset for tool marker\(s\) \[4\]"):
        single.with_tip_offsets({9: np.zeros(3)})


@pytest.mark.parametrize(
    ("text", "complaint"),
    [
        ("target: {id: 0, side_m: 0.06}\n", "has a dictionary, and target and tool"),
        ("target: {id: 0, side_m: 0.06}\ntool: {id: 0, side_m: 0.06}\n", r"\[0\] appear more than once"),
        (
            "target: {id: 0, side_m: 6}\ntool: {id: 1, side_m: 0.06}\n",
            "side_m is the black square's side in metres",
        ),
        ("target: {id: 0, size: 0.06}\ntool: {id: 1, side_m: 0.06}\n", "target: a marker is"),
        (
            "dictionary: DICT_9X9_1\ntarget: {id: 0, side_m: 0.06}\ntool: {id: 1, side_m: 0.06}\n",
            "unknown marker dictionary",
        ),
    ],
)
def test_a_bad_marker_setup_is_named_with_what_is_wrong(tmp_path: Path, text: str, complaint: str):
    path = tmp_path / "markers.yaml"
    path.write_text(text)
    with pytest.raises(MarkerError, match=complaint) as raised:
        MarkerSetup.load(path)
    assert str(path) in str(raised.value)


def test_a_tip_offset_file_gives_each_markers_offset_and_its_standard_error(tmp_path: Path):
    path = tmp_path / "tip.yaml"
    path.write_text(
        "tool_markers:\n"
        "  2: {tip_offset_marker_m: [0.07, -0.05, -0.1], tip_offset_sigma_mm: [0.2, 0.1, 0.05]}\n"
        "  3: {tip_offset_marker_m: [-0.07, -0.05, -0.1]}\n"
    )
    loaded = load_tip_offsets(path)
    np.testing.assert_allclose(loaded.offsets_marker_m[2], [0.07, -0.05, -0.1])
    np.testing.assert_allclose(loaded.sigmas_marker_m[2], [2e-4, 1e-4, 5e-5])
    np.testing.assert_allclose(loaded.sigmas_marker_m[3], [0.0, 0.0, 0.0])  # an older file: none given
    path.write_text(
        "tool_markers:\n  2: {tip_offset_marker_m: [0.07, -0.05, -0.1], tip_offset_sigma_mm: [-1, 0, 0]}\n"
    )
    with pytest.raises(PivotError, match="tip_offset_sigma_mm must be >= 0"):
        load_tip_offsets(path)
