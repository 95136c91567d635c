"""services.vision.charuco: intrinsics from ChArUco views of a camera whose lens is known exactly,
synthesised by ``tests/services/vision/synthetic_views.py``."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from services.vision.charuco import SPEC_FORMAT, CharucoBoardSpec, IntrinsicsFit, calibrate_intrinsics
from services.vision.intrinsics import Intrinsics
from tests.services.vision.synthetic_views import (
    BACKGROUND,
    HEIGHT,
    TRUTH,
    WIDTH,
    board_px_from_m,
    noisy,
    truth_camera,
)

BOARD = CharucoBoardSpec(7, 5, 0.04, 0.03)
PX_PER_SQUARE, MARGIN_PX = 120, 40
N_VIEWS = 18
CENTRE_BOARD_M = np.array([BOARD.squares_x * BOARD.square_m / 2, BOARD.squares_y * BOARD.square_m / 2, 0])


@pytest.fixture(scope="module")
def views() -> list[np.ndarray]:
    camera, rng = truth_camera(), np.random.default_rng(7)
    board_image = BOARD.image(PX_PER_SQUARE, MARGIN_PX)
    to_px = board_px_from_m(PX_PER_SQUARE, BOARD.square_m, MARGIN_PX - 0.5)
    return [
        noisy(camera.render(board_image, to_px, R, t), rng)
        for R, t in camera.view_poses(CENTRE_BOARD_M, N_VIEWS, seed=1)
    ]


@pytest.fixture(scope="module")
def fit(views: list[np.ndarray]) -> IntrinsicsFit:
    return calibrate_intrinsics(views, BOARD)


def test_fit_recovers_the_camera(fit: IntrinsicsFit) -> None:
    K = fit.intrinsics
    assert fit.views_used == tuple(range(N_VIEWS)) and fit.views_rejected == ()
    assert abs(K.fx / TRUTH.fx - 1) < 0.005 and abs(K.fy / TRUTH.fy - 1) < 0.005
    assert np.allclose(K.camera_matrix[:2, 2], TRUTH.camera_matrix[:2, 2], atol=3.0)
    assert K.distortion.size == 5
    assert K.distortion[0] == pytest.approx(TRUTH.distortion[0], rel=0.1)
    assert K.size == TRUTH.size
    assert fit.rms_px <= 0.5
    assert len(fit.per_view_rms_px) == len(fit.corners_used) == N_VIEWS
    assert max(fit.per_view_rms_px) <= 0.5
    assert sum(fit.corners_used) > 10 * N_VIEWS


def test_the_fit_predicts_views_it_was_not_fitted_to(fit: IntrinsicsFit) -> None:
    # gauge-free: cx, cy trade against the views' rotations, k1..k3 against each other, the images not
    K = fit.intrinsics
    corners_board_m = np.asarray(BOARD.board().getChessboardCorners(), float)
    worst_px = []
    for R_cam_board, t_cam_board_m in truth_camera().view_poses(CENTRE_BOARD_M, 20, seed=2):
        seen_px = TRUTH.project(corners_board_m @ R_cam_board.T + t_cam_board_m)
        inside = np.all((seen_px >= 0) & (seen_px < [WIDTH, HEIGHT]), axis=1)
        _, rvec, tvec = cv2.solvePnP(corners_board_m[inside], seen_px[inside], K.camera_matrix, K.distortion)
        predicted_px, _ = cv2.projectPoints(
            corners_board_m[inside], rvec, tvec, K.camera_matrix, K.distortion
        )
        worst_px.append(np.abs(predicted_px.reshape(-1, 2) - seen_px[inside]).max())
    assert max(worst_px) < 0.2


def test_a_blank_image_is_rejected_with_its_reason(views: list[np.ndarray]) -> None:
    blank = np.full((HEIGHT, WIDTH), BACKGROUND, np.uint8)
    fit = calibrate_intrinsics([*views[:5], blank, *views[5:8]], BOARD)
    assert fit.views_used == (0, 1, 2, 3, 4, 6, 7, 8)
    [rejected] = fit.views_rejected
    assert (rejected.index, rejected.name, rejected.reason) == (5, "image 5", "no board seen")


def test_views_with_too_few_corners_are_refused(views: list[np.ndarray]) -> None:
    corners_on_board = (BOARD.squares_x - 1) * (BOARD.squares_y - 1)
    with pytest.raises(
        ValueError, match=rf"0 of 6 usable; image 0: too few corners: \d+ < {corners_on_board + 1}"
    ):
        calibrate_intrinsics(views[:6], BOARD, min_corners=corners_on_board + 1)


def test_fewer_than_four_views_are_refused(views: list[np.ndarray]) -> None:
    blank = np.zeros((HEIGHT, WIDTH), np.uint8)
    with pytest.raises(
        ValueError, match="at least 4 views of the board, 3 of 4 usable; image 3: no board seen"
    ):
        calibrate_intrinsics([*views[:3], blank], BOARD)


def test_images_of_different_sizes_are_refused(views: list[np.ndarray]) -> None:
    smaller = cv2.resize(views[4], (320, 240))
    with pytest.raises(ValueError, match="the first is 640x480, image 4 is 320x240"):
        calibrate_intrinsics([*views[:4], smaller], BOARD)


def test_paths_and_colour_images_fit_as_the_grey_arrays_do(views: list[np.ndarray], tmp_path: Path) -> None:
    paths = []
    for i, image in enumerate(views[:6]):
        paths.append(tmp_path / f"view{i}.png")
        assert cv2.imwrite(str(paths[-1]), image)
    from_arrays = calibrate_intrinsics(views[:6], BOARD)
    from_paths = calibrate_intrinsics(paths, BOARD)
    from_bgr = calibrate_intrinsics([cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) for image in views[:6]], BOARD)
    for other in (from_paths, from_bgr):
        assert np.array_equal(other.intrinsics.camera_matrix, from_arrays.intrinsics.camera_matrix)
        assert np.array_equal(other.intrinsics.distortion, from_arrays.intrinsics.distortion)
        assert other.rms_px == from_arrays.rms_px


def test_unreadable_files_are_named(views: list[np.ndarray], tmp_path: Path) -> None:
    missing = tmp_path / "absent.png"
    with pytest.raises(ValueError, match=f"no image file {missing}"):
        calibrate_intrinsics([*views[:4], missing], BOARD)
    garbage = tmp_path / "notes.png"
    garbage.write_text("not a picture")
    with pytest.raises(ValueError, match=f"cannot read {garbage}"):
        calibrate_intrinsics([garbage], BOARD)


def test_images_that_are_not_uint8_grey_or_bgr_are_refused(views: list[np.ndarray]) -> None:
    with pytest.raises(ValueError, match="image 0 must be uint8, got float64"):
        calibrate_intrinsics([views[0].astype(float)], BOARD)
    with pytest.raises(ValueError, match=r"image 0 must be grey \(H, W\) or BGR \(H, W, 3\)"):
        calibrate_intrinsics([np.zeros((HEIGHT, WIDTH, 4), np.uint8)], BOARD)
    with pytest.raises(ValueError, match="a sequence of images or paths, got a single one"):
        calibrate_intrinsics(views[0], BOARD)


def test_the_rational_model_fits_eight_coefficients(views: list[np.ndarray]) -> None:
    fit = calibrate_intrinsics(views, BOARD, distortion_model="rational_polynomial")
    assert fit.intrinsics.distortion.size == 8
    assert fit.rms_px <= 0.5


def test_the_board_image_shows_every_corner() -> None:
    image = BOARD.image(PX_PER_SQUARE, MARGIN_PX)
    assert image.dtype == np.uint8 and image.shape == (5 * PX_PER_SQUARE + 80, 7 * PX_PER_SQUARE + 80)
    corners_px, ids, _, _ = cv2.aruco.CharucoDetector(BOARD.board()).detectBoard(image)
    assert len(ids) == (BOARD.squares_x - 1) * (BOARD.squares_y - 1)
    # the first inner corner is one square in from the margin, on a pixel edge
    first = corners_px.reshape(-1, 2)[np.argmin(ids.ravel())]
    assert np.allclose(first, MARGIN_PX - 0.5 + PX_PER_SQUARE, atol=0.1)
    with pytest.raises(ValueError, match="markers 6.0 px wide; they need at least 7"):
        BOARD.image(8, 0)


def test_parse_reads_the_command_line_form() -> None:
    spec = CharucoBoardSpec.parse("squares=7x5, square=0.04, marker=0.03, dict=DICT_APRILTAG_36h11")
    assert spec == CharucoBoardSpec(7, 5, 0.04, 0.03, "DICT_APRILTAG_36h11")
    assert CharucoBoardSpec.parse("marker=0.015,squares=10x8,square=0.02").dictionary == "DICT_5X5_100"


@pytest.mark.parametrize(
    ("text", "complaint"),
    [
        ("squares=7x5,square=0.04", "missing marker"),
        ("squares=7x5,square=0.04,marker=0.03,colour=red", "unknown key 'colour'"),
        ("squares=7x5,square=0.04,marker=0.03,square=0.05", "square given twice"),
        ("squares=7by5,square=0.04,marker=0.03", "squares must be <X>x<Y> whole numbers, got '7by5'"),
        ("squares=7x5,square=4cm,marker=0.03", "square and marker must be lengths in metres"),
        ("squares=7x5,0.04,marker=0.03", "'0.04' is not key=value"),
        (
            "squares=7x5,square=0.04,marker=0.05",
            r"marker_m must be positive and smaller than square_m \(0.04 m\)",
        ),
        (
            "squares=7x5,square=0.04,marker=0.03,dict=DICT_9X9",
            "unknown marker dictionary 'DICT_9X9'; OpenCV has ArUco ",
        ),
        ("squares=1x5,square=0.04,marker=0.03", "squares_x must be a whole number of squares, at least 2"),
        ("squares=11x11,square=0.04,marker=0.03,dict=DICT_4X4_50", "needs 60 markers; DICT_4X4_50 has 50"),
    ],
)
def test_parse_says_what_is_wrong(text: str, complaint: str) -> None:
    with pytest.raises(ValueError, match=complaint) as raised:
        CharucoBoardSpec.parse(text)
    assert str(raised.value).endswith(f"; the format is {SPEC_FORMAT}")


def test_an_unknown_dictionary_lists_the_known_ones() -> None:
    with pytest.raises(ValueError) as raised:
        CharucoBoardSpec(7, 5, 0.04, 0.03, "5X5_100")
    assert "DICT_5X5_100" in str(raised.value) and "DICT_APRILTAG_36H11" in str(raised.value)


def test_the_cli_writes_intrinsics_from_a_folder_of_images(
    views: list[np.ndarray], tmp_path: Path, capsys
) -> None:
    from handeye.cli import main

    folder = tmp_path / "board"
    folder.mkdir()
    for i, view in enumerate(views):
        cv2.imwrite(str(folder / f"view_{i:02d}.png"), view)
    out = tmp_path / "camera.yaml"
    board = "squares=7x5,square=0.04,marker=0.03"
    argv = ["vision", "intrinsics", "--images", str(folder), "--board", board, "--out", str(out)]
    assert main([*argv, "--format", "ros"]) == 0
    answer = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert answer["rms_px"] <= 0.5 and answer["views_used"] == len(views)
    assert abs(Intrinsics.load(out).fx / TRUTH.fx - 1) < 0.005
    argv[3] = str(tmp_path / "none")
    assert main(argv) == 2
    assert "not a folder" in capsys.readouterr().err
