"""The camera driver's transform (services/calibration/camera_root.py): every form it is given in
reads to the same transform, ``base -> root`` composed with it is the calibration, and what is no
rigid transform, or names other frames, is refused in one line."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from services.calibration.camera_root import (
    DriverTransform,
    DriverTransformError,
    base_to_root,
    load_driver_transform,
    parse_numbers,
    rigid,
)
from services.task.camera import R_from_quaternion, quaternion_from_R


def random_transform(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    T[:3, 3] = rng.uniform(-0.1, 0.1, 3)
    return T


def pose(T: np.ndarray) -> tuple[list[float], list[float]]:
    return T[:3, 3].tolist(), quaternion_from_R(T[:3, :3]).tolist()


def matrix(position_m, quaternion_wxyz) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R_from_quaternion(quaternion_wxyz), position_m
    return T


@pytest.mark.parametrize("seed", range(5))
def test_base_to_root_composed_with_the_drivers_transform_is_the_calibration(seed):
    T_base_cam = random_transform(100 + seed)
    T_base_cam[:3, 3] *= 20  # a camera metres from the base
    T_root_optical = random_transform(seed)
    position_m, quaternion_wxyz = base_to_root(*pose(T_base_cam), T_root_optical)
    assert np.abs(np.linalg.norm(quaternion_wxyz) - 1) < 1e-12
    T_base_root = matrix(position_m, quaternion_wxyz)
    assert np.abs(T_base_root @ T_root_optical - T_base_cam).max() < 1e-9
    assert np.abs(T_base_root - T_base_cam).max() > 1e-3  # a real move, not the calibration again


def test_every_form_reads_to_the_same_transform(tmp_path):
    T = random_transform(7)
    xyz, (w, x, y, z) = pose(T)
    forms = {
        "numbers": parse_numbers(",".join(map(repr, [*xyz, x, y, z, w])), "t"),
        "16 numbers, spaces": parse_numbers(" ".join(map(repr, T.ravel().tolist())), "t"),
    }
    documents = {
        "mapping.yaml": {
            "translation": dict(zip("xyz", xyz, strict=True)),
            "rotation": {"x": x, "y": y, "z": z, "w": w},
        },
        "lists.yaml": {"translation": xyz, "rotation": [x, y, z, w]},
        "matrix.json": {"matrix": T.tolist(), "frame_id": "camera_link"},
    }
    for name, document in documents.items():
        (tmp_path / name).write_text(json.dumps(document))  # JSON is YAML too
        forms[name] = load_driver_transform(tmp_path / name).T_root_optical
    for name, read in forms.items():
        assert np.abs(read - T).max() < 1e-12, name
    assert load_driver_transform(tmp_path / "matrix.json").root_frame == "camera_link"
    assert DriverTransform(T).xyz_quaternion() == pytest.approx([*xyz, x, y, z, w], abs=1e-12)


def test_a_transform_printed_to_3_decimals_is_taken_and_made_exactly_rigid():
    T = random_transform(3)
    T_printed = np.round(T, 3)
    taken = rigid(T_printed, "m")
    assert np.abs(taken[:3, :3].T @ taken[:3, :3] - np.eye(3)).max() < 1e-12
    assert np.abs(taken - T).max() < 2e-3
    q = np.round(Rotation.from_matrix(T[:3, :3]).as_quat(), 3)  # x, y, z, w
    numbers = parse_numbers(",".join(map(str, [*T[:3, 3], *q])), "q")
    assert np.abs(numbers[:3, :3] - T[:3, :3]).max() < 2e-3


@pytest.mark.parametrize(
    ("text", "says"),
    [
        ("1,2,3", "must be x,y,z,qx,qy,qz,qw"),
        ("a,b,c,d,e,f,g", "must be x,y,z,qx,qy,qz,qw"),
        ("0,0,0,0,0,0,1.1", "must be a unit quaternion (x, y, z, w); its norm is 1.1"),
        ("0,0,0,0,0,0,nan", "not finite"),
        ("1.01 0 0 0  0 1 0 0  0 0 1 0  0 0 0 1", "is not rigid: its 3 x 3 part is 0.0201 from orthonormal"),
        ("1 0.1 0 0  0 1 0 0  0 0 1 0  0 0 0 1", "is not rigid"),  # a shear
        ("-1 0 0 0  0 1 0 0  0 0 1 0  0 0 0 1", "with determinant -1"),  # a mirror
        ("1 0 0 0  0 1 0 0  0 0 1 0  0 0 1 1", "last row must be 0 0 0 1"),
    ],
)
def test_numbers_that_are_no_rigid_transform_are_refused_in_one_line(text, says):
    with pytest.raises(DriverTransformError) as refused:
        parse_numbers(text, "--root-to-optical")
    message = str(refused.value)
    assert says in message and message.startswith("--root-to-optical") and "\n" not in message


@pytest.mark.parametrize(
    ("content", "says"),
    [
        (
            "translation: [0, 0, 0]\nrotation: [0, 0, 0, 1]\nparent: camera_link\n",
            "unknown key 'parent' (the keys are frame_id, child_frame_id, translation, rotation, matrix)",
        ),
        ("translation: [0, 0, 0]\n", "rotation (x, y, z, w) must be 4 numbers, got None"),
        ("matrix: [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]\n", "matrix must be 4 x 4 numbers"),
        ("matrix: [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]\n", "matrix is not rigid"),
        (
            "matrix: [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]\nrotation: [0, 0, 0, 1]\n",
            "either matrix, or translation and rotation",
        ),
        (
            "translation: {x: 0, y: 0}\nrotation: [0, 0, 0, 1]\n",
            "translation must have the keys x, y, z, got x, y",
        ),
        ("translation: [0, 0, a]\nrotation: [0, 0, 0, 1]\n", "translation (x, y, z) must be 3 numbers"),
        ("frame_id: [camera_link]\nmatrix: []\n", "frame_id must be a frame name"),
        ("- 1\n- 2\n", "must be a mapping of frame_id, child_frame_id, translation, rotation, matrix"),
        ("translation: [0, 0\n", "is not YAML: line"),
    ],
)
def test_a_file_that_is_no_transform_is_refused_in_one_line_naming_it(tmp_path, content, says):
    path = tmp_path / "driver.yaml"
    path.write_text(content)
    with pytest.raises(DriverTransformError) as refused:
        load_driver_transform(path)
    message = str(refused.value)
    assert says in message and str(path) in message and "\n" not in message


def test_the_frames_a_source_names_are_checked_against_the_exports():
    T = random_transform(1)
    from_file = DriverTransform(T, "camera_link", "camera_color_optical_frame", "from driver.yaml")
    named = from_file.named(None, "camera_color_optical_frame")
    assert (named.root_frame, named.optical_frame) == ("camera_link", "camera_color_optical_frame")
    assert from_file.named("camera_link", "camera_color_optical_frame").root_frame == "camera_link"
    with pytest.raises(
        DriverTransformError, match=re.escape("is from 'camera_link' (from driver.yaml), not")
    ):
        from_file.named("cam1_link", "camera_color_optical_frame")
    with pytest.raises(DriverTransformError, match="but the calibration is of 'camera_depth_optical_frame'"):
        from_file.named(None, "camera_depth_optical_frame")
    with pytest.raises(DriverTransformError, match="no camera root frame is named"):
        DriverTransform(T).named(None, "camera_color_optical_frame")
    with pytest.raises(DriverTransformError, match="are both 'camera'"):
        DriverTransform(T).named("camera", "camera")
