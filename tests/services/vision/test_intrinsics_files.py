"""Intrinsics files as users' tools write them (issue 32, item 4): OpenCV's FileStorage in YAML
and XML, with 2-D and 1-D (nd-matrix) arrays, read by cv2.FileStorage; ROS camera_info of each
distortion_model; every coefficient count written and read back exactly; a fisheye (ROS's
equidistant) file used as OpenCV's fisheye model, never read as plumb_bob."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from services.vision.intrinsics import Intrinsics, IntrinsicsError

K = np.array([[1159.1, 0.0, 641.3], [0.0, 1158.7, 478.9], [0.0, 0.0, 1.0]])
# OpenCV's vector at every length it takes: k1, k2, p1, p2, k3, k4, k5, k6, s1..s4, tx, ty.
OPENCV_VECTOR = np.array(
    [-0.1, 0.05, 0.001, -0.0005, 0.01, 0.002, -0.003, 0.0004, 1e-4, -2e-4, 3e-4, -4e-4, 1e-3, -2e-3]
)
FISHEYE = Intrinsics(K, np.array([0.05, -0.01, 0.003, -0.0005]), 1280, 960, "fisheye")
POINTS_M = np.array([[0.3, -0.2, 1.5], [-0.45, 0.33, 1.2], [0.0, 0.0, 2.0], [0.6, 0.4, 0.9]])


def camera(count: int) -> Intrinsics:
    return Intrinsics(K, OPENCV_VECTOR[:count], 1280, 960)


def assert_same(back: Intrinsics, written: Intrinsics) -> None:
    """Read back bit for bit: matrix, coefficients (their count too), size and lens."""
    np.testing.assert_array_equal(back.camera_matrix, written.camera_matrix)
    np.testing.assert_array_equal(back.distortion, written.distortion)
    assert (back.size, back.lens) == (written.size, written.lens)


# -- each form written and read back exactly ---------------------------------------------------------


@pytest.mark.parametrize("suffix", ["yaml", "xml"])
@pytest.mark.parametrize("count", [0, 4, 5, 8, 12, 14])
def test_every_coefficient_count_round_trips_through_opencvs_files(tmp_path: Path, suffix: str, count: int):
    path = tmp_path / f"camera.{suffix}"
    camera(count).save(path, "opencv")
    assert path.read_text().startswith("<?xml" if suffix == "xml" else "%YAML")
    assert_same(Intrinsics.load(path), camera(count))


@pytest.mark.parametrize("suffix", ["yaml", "xml"])
def test_a_fisheye_round_trips_through_opencvs_files_with_its_flag(tmp_path: Path, suffix: str):
    path = tmp_path / f"camera.{suffix}"
    FISHEYE.save(path, "opencv")
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    assert int(storage.getNode("fisheye_model").real()) == 1  # what OpenCV's calibration sample writes
    storage.release()
    assert_same(Intrinsics.load(path), FISHEYE)


@pytest.mark.parametrize(("count", "model"), [(5, "plumb_bob"), (8, "rational_polynomial")])
def test_ros_counts_round_trip_as_they_are(tmp_path: Path, count: int, model: str):
    path = tmp_path / "camera.yaml"
    camera(count).save(path, "ros")
    assert yaml.safe_load(path.read_text())["distortion_model"] == model
    assert_same(Intrinsics.load(path), camera(count))


def test_a_fisheye_round_trips_through_ros_as_equidistant(tmp_path: Path):
    path = tmp_path / "camera.yaml"
    FISHEYE.save(path, "ros")
    document = yaml.safe_load(path.read_text())
    assert document["distortion_model"] == "equidistant"
    assert document["distortion_coefficients"]["data"] == FISHEYE.distortion.tolist()
    assert_same(Intrinsics.load(path), FISHEYE)


@pytest.mark.parametrize(("count", "model", "kept"), [(0, "plumb_bob", 0), (4, "plumb_bob", 4)])
def test_short_vectors_are_padded_with_zeros_for_ros_never_repeated(
    tmp_path: Path, count: int, model: str, kept: int
):
    """np.resize wrote [k1, k2, p1, p2] as [k1, k2, p1, p2, k1]: k1 again as k3."""
    path = tmp_path / "camera.yaml"
    camera(count).save(path, "ros")
    document = yaml.safe_load(path.read_text())
    assert document["distortion_model"] == model
    assert document["distortion_coefficients"]["data"] == [
        *OPENCV_VECTOR[:kept].tolist(),
        *[0.0] * (5 - kept),
    ]
    back = Intrinsics.load(path)
    np.testing.assert_array_equal(back.project(POINTS_M), camera(count).project(POINTS_M))


def test_long_vectors_go_to_ros_when_their_tail_is_zero_and_are_refused_otherwise(tmp_path: Path):
    path = tmp_path / "camera.yaml"
    rational = Intrinsics(K, np.r_[OPENCV_VECTOR[:8], np.zeros(6)], 1280, 960)
    rational.save(path, "ros")
    document = yaml.safe_load(path.read_text())
    assert document["distortion_model"] == "rational_polynomial"
    np.testing.assert_array_equal(Intrinsics.load(path).distortion, OPENCV_VECTOR[:8])
    with pytest.raises(IntrinsicsError, match="these 14 coefficients have no ROS form: save as opencv"):
        camera(14).save(path, "ros")


# -- files as OpenCV itself writes them ---------------------------------------------------------------


def opencv_file(path: Path, distortion: np.ndarray, **extra: int) -> Path:
    """A file as cv2.FileStorage writes it (its format from the name's suffix), in the keys of
    OpenCV's calibration sample."""
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    storage.write("image_width", 1280)
    storage.write("image_height", 960)
    for key, value in extra.items():
        storage.write(key, value)
    storage.write("camera_matrix", K)
    storage.write("distortion_coefficients", distortion)
    storage.release()
    return path


@pytest.mark.parametrize("suffix", ["yaml", "xml"])
@pytest.mark.parametrize(
    ("distortion", "tag"),
    [(OPENCV_VECTOR[:5].reshape(1, 5), "opencv-matrix"), (OPENCV_VECTOR[:5], "opencv-nd-matrix")],
    ids=["matrix", "nd-matrix"],
)
def test_opencvs_own_files_are_read(tmp_path: Path, suffix: str, distortion: np.ndarray, tag: str):
    path = opencv_file(tmp_path / f"camera.{suffix}", distortion)
    assert tag in path.read_text()  # the form under test is what OpenCV wrote
    assert_same(Intrinsics.load(path), camera(5))


def test_opencvs_calibration_sample_fisheye_file_is_a_fisheye(tmp_path: Path):
    path = opencv_file(tmp_path / "fisheye.yaml", FISHEYE.distortion.reshape(4, 1), fisheye_model=1)
    assert_same(Intrinsics.load(path), FISHEYE)


def test_the_old_yaml_header_and_a_hand_edited_tagged_file_are_read(tmp_path: Path):
    """OpenCV before 4.x wrote ``%YAML:1.0``; a file with the tags but no header is FileStorage's too."""
    body = (
        "image_width: 1280\nimage_height: 960\n"
        "camera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n"
        f"   data: {K.ravel().tolist()}\n"
        "distortion_coefficients: !!opencv-nd-matrix\n   sizes: [ 5 ]\n   dt: d\n"
        f"   data: {OPENCV_VECTOR[:5].tolist()}\n"
    )
    for name, text in (("old.yaml", "%YAML:1.0\n---\n" + body), ("bare.yaml", body)):
        path = tmp_path / name
        path.write_text(text)
        assert_same(Intrinsics.load(path), camera(5))


# -- ROS files of each distortion model ---------------------------------------------------------------


def ros_file(path: Path, model: str, coefficients: list[float]) -> Path:
    """A camera_info file laid out as camera_calibration_parsers writes it."""
    projection = np.hstack([K, np.zeros((3, 1))]).ravel().tolist()
    path.write_text(
        "image_width: 1280\nimage_height: 960\ncamera_name: narrow_stereo\n"
        f"camera_matrix:\n  rows: 3\n  cols: 3\n  data: {K.ravel().tolist()}\n"
        f"distortion_model: {model}\n"
        f"distortion_coefficients:\n  rows: 1\n  cols: {len(coefficients)}\n  data: {coefficients}\n"
        "rectification_matrix:\n  rows: 3\n  cols: 3\n  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]\n"
        f"projection_matrix:\n  rows: 3\n  cols: 4\n  data: {projection}\n"
    )
    return path


@pytest.mark.parametrize(("model", "count"), [("plumb_bob", 5), ("rational_polynomial", 8)])
def test_ros_pinhole_models_are_opencvs_vector(tmp_path: Path, model: str, count: int):
    back = Intrinsics.load(ros_file(tmp_path / "camera.yaml", model, OPENCV_VECTOR[:count].tolist()))
    assert_same(back, camera(count))


def test_a_ros_equidistant_file_is_used_as_opencvs_fisheye(tmp_path: Path):
    back = Intrinsics.load(ros_file(tmp_path / "camera.yaml", "equidistant", FISHEYE.distortion.tolist()))
    assert_same(back, FISHEYE)
    # Projected and undistorted by cv2.fisheye: read as plumb_bob (k1, k2, p1, p2) the pixels differ.
    fisheye_uv, _ = cv2.fisheye.projectPoints(
        POINTS_M.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, back.distortion
    )
    np.testing.assert_array_equal(back.project(POINTS_M), fisheye_uv.reshape(-1, 2))
    assert np.abs(back.project(POINTS_M) - camera(4).project(POINTS_M)).max() > 50
    np.testing.assert_allclose(
        back.normalised(back.project(POINTS_M)), POINTS_M[:, :2] / POINTS_M[:, 2:], atol=1e-12
    )


def test_a_fisheye_without_distortion_is_still_a_fisheye():
    """k1..k4 = 0 is r = theta, not the pinhole's r = tan(theta): no pinhole shortcut."""
    lens = Intrinsics(K, np.zeros(4), 1280, 960, "fisheye")
    np.testing.assert_allclose(
        lens.normalised(lens.project(POINTS_M)), POINTS_M[:, :2] / POINTS_M[:, 2:], atol=1e-12
    )
    assert np.abs(lens.project(POINTS_M) - camera(0).project(POINTS_M)).max() > 50


# -- refused, never misread ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("model", "coefficients", "complaint"),
    [
        (
            "fisheye",
            [0.1, 0.0, 0.0, 0.0],
            "distortion_model must be plumb_bob, rational_polynomial or "
            "equidistant \\(OpenCV's fisheye\\), got 'fisheye'",
        ),
        ("kannala_brandt", [0.1, 0.0, 0.0, 0.0], "got 'kannala_brandt'"),
        (
            "equidistant",
            [0.1, 0.0, 0.0, 0.0, 0.0],
            "a fisheye \\(equidistant\\) lens has 4 distortion coefficients k1, k2, k3, k4, got 5",
        ),
    ],
)
def test_a_model_this_reader_cannot_use_is_refused_by_name(
    tmp_path: Path, model: str, coefficients: list[float], complaint: str
):
    path = ros_file(tmp_path / "camera.yaml", model, coefficients)
    with pytest.raises(IntrinsicsError, match=complaint) as raised:
        Intrinsics.load(path)
    assert str(raised.value).startswith(f"{path}: ") and "\n" not in str(raised.value)


@pytest.mark.parametrize(
    ("text", "complaint"),
    [
        (
            '<?xml version="1.0"?>\n<opencv_storage>\n<image_width>4</image_height>\n',
            "line 3: Mismatched closing tag",
        ),
        ("%YAML:1.0\n---\ncamera_matrix: [\n", "is not OpenCV FileStorage: line 3: "),
        (
            "%YAML:1.0\n---\nimage_width: 4\nimage_height: 4\ncamera_matrix: !!opencv-nd-matrix\n"
            "   sizes: [ 3, 3 ]\n   dt: d\n   data: [ 1., 0., 0. ]\n",
            "camera_matrix: 3 numbers for 3 x 3",
        ),
        (
            "%YAML:1.0\n---\nimage_width: 4\nimage_height: 4\nfisheye_model: 1\n"
            "distortion_model: plumb_bob\ncamera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n"
            "   dt: d\n   data: [ 1., 0., 2., 0., 1., 2., 0., 0., 1. ]\n",
            "distortion_model plumb_bob and fisheye_model 1 disagree",
        ),
    ],
)
def test_a_bad_filestorage_file_is_named_with_what_is_wrong(tmp_path: Path, text: str, complaint: str):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(IntrinsicsError, match=complaint) as raised:
        Intrinsics.load(path)
    assert str(path) in str(raised.value) and "\n" not in str(raised.value)
