"""The boards people print: a ChArUco board in the legacy layout (OpenCV before 4.6, calib.io's
generator), a board of another dictionary than the one given, and a plain chessboard; each seen by
the known camera of ``tests/services/vision/synthetic_views.py``."""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from handeye.cli import main
from services.vision.charuco import SPEC_FORMAT, CharucoBoardSpec, calibrate_intrinsics, parse_board
from services.vision.chessboard import CHESSBOARD_FORMAT, ChessboardSpec
from services.vision.intrinsics import Intrinsics
from tests.services.vision.synthetic_views import TRUTH, board_px_from_m, noisy, truth_camera

# an even number of rows: the layouts differ (with an odd number they are one board)
LEGACY = CharucoBoardSpec(7, 6, 0.04, 0.03, legacy=True)
CHESSBOARD = ChessboardSpec(9, 6, 0.025)
PX_PER_SQUARE, MARGIN_PX = 120, 40


def charuco_views(board: CharucoBoardSpec, n: int, seed: int) -> list[np.ndarray]:
    camera, rng = truth_camera(), np.random.default_rng(seed)
    image = board.image(PX_PER_SQUARE, MARGIN_PX)
    to_px = board_px_from_m(PX_PER_SQUARE, board.square_m, MARGIN_PX - 0.5)
    centre_board_m = np.array([board.squares_x, board.squares_y, 0]) * board.square_m / 2
    return [
        noisy(camera.render(image, to_px, R, t), rng) for R, t in camera.view_poses(centre_board_m, n, seed)
    ]


def write_folder(folder: Path, views: list[np.ndarray]) -> Path:
    folder.mkdir()
    for i, view in enumerate(views):
        assert cv2.imwrite(str(folder / f"view_{i:02d}.png"), view)
    return folder


def intrinsics_cli(folder: Path, board: str, out: Path, capsys) -> tuple[int, dict | None, str]:
    code = main(["vision", "intrinsics", "--images", str(folder), "--board", board, "--out", str(out)])
    captured = capsys.readouterr()
    lines = captured.out.strip().splitlines()
    return code, json.loads(lines[-1]) if code == 0 else None, captured.err


def assert_focal_within(intrinsics: Intrinsics, share: float) -> None:
    assert abs(intrinsics.fx / TRUTH.fx - 1) < share and abs(intrinsics.fy / TRUTH.fy - 1) < share


# -- legacy ChArUco --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def legacy_views() -> list[np.ndarray]:
    return charuco_views(LEGACY, 12, seed=4)


def test_a_legacy_board_is_read_in_its_own_layout_when_it_is_not_said(legacy_views: list[np.ndarray]) -> None:
    as_given = CharucoBoardSpec(7, 6, 0.04, 0.03)
    assert not as_given.legacy
    fit = calibrate_intrinsics(legacy_views, as_given)
    assert fit.views_used == tuple(range(12)) and fit.views_rejected == ()
    # a view that misses the board's first or last column reads in either layout, as the same
    # corners one square along; every view that shows it whole reads only in the legacy one
    assert len(fit.legacy_views) >= 8
    assert_focal_within(fit.intrinsics, 0.005)
    assert fit.rms_px < 0.3


def test_a_legacy_board_said_to_be_one_fits_alike(legacy_views: list[np.ndarray]) -> None:
    said = calibrate_intrinsics(legacy_views, LEGACY)
    found = calibrate_intrinsics(legacy_views, CharucoBoardSpec(7, 6, 0.04, 0.03))
    assert said.legacy_views == tuple(range(12))
    assert_focal_within(said.intrinsics, 0.005)
    assert np.allclose(said.intrinsics.camera_matrix, found.intrinsics.camera_matrix, rtol=1e-5)


def test_a_board_in_opencvs_layout_said_to_be_legacy_is_read_too() -> None:
    views = charuco_views(CharucoBoardSpec(7, 6, 0.04, 0.03), 5, seed=8)
    fit = calibrate_intrinsics(views, LEGACY)
    assert fit.views_used == tuple(range(5))
    assert len(fit.legacy_views) < 5  # the views that show the board whole read in OpenCV's layout


def test_the_legacy_board_image_is_the_legacy_layout() -> None:
    # the top-left square of a legacy board with an even number of rows is white, OpenCV's black
    legacy = LEGACY.image(PX_PER_SQUARE, 0)
    current = CharucoBoardSpec(7, 6, 0.04, 0.03).image(PX_PER_SQUARE, 0)
    assert legacy[:4, :4].min() == 255 and current[:4, :4].max() == 0
    odd_rows = CharucoBoardSpec(7, 5, 0.04, 0.03)
    assert np.array_equal(
        odd_rows.image(PX_PER_SQUARE, 0),
        CharucoBoardSpec(7, 5, 0.04, 0.03, legacy=True).image(PX_PER_SQUARE, 0),
    )


def test_the_cli_says_the_board_was_legacy(legacy_views: list[np.ndarray], tmp_path: Path, capsys) -> None:
    folder = write_folder(tmp_path / "legacy", legacy_views)
    code, answer, err = intrinsics_cli(
        folder, "squares=7x6,square=0.04,marker=0.03", tmp_path / "c.yaml", capsys
    )
    assert code == 0 and answer is not None
    assert answer["legacy_layout"] is True and answer["views_used"] == 12
    assert "read in the legacy ChArUco layout" in err and "legacy=true in --board" in err
    assert_focal_within(Intrinsics.load(tmp_path / "c.yaml"), 0.005)
    code, answer, err = intrinsics_cli(
        folder, "squares=7x6,square=0.04,marker=0.03,legacy=true", tmp_path / "c.yaml", capsys
    )
    assert code == 0 and answer is not None and answer["legacy_layout"] is True and err == ""


# -- another dictionary ---------------------------------------------------------------------------


def test_a_board_of_another_dictionary_is_named(tmp_path: Path, capsys) -> None:
    printed = CharucoBoardSpec(7, 5, 0.04, 0.03, "DICT_4X4_50")
    views = charuco_views(printed, 4, seed=5)
    with pytest.raises(ValueError) as raised:
        calibrate_intrinsics(views, CharucoBoardSpec(7, 5, 0.04, 0.03))
    hint = (
        r"no board seen: \d+ markers of DICT_4X4_50 seen, none of DICT_5X5_100; "
        r"is the board dict=DICT_4X4_50\?"
    )
    assert len(re.findall(hint, str(raised.value))) == 4
    assert calibrate_intrinsics(views, printed).views_used == (0, 1, 2, 3)
    folder = write_folder(tmp_path / "other", views)
    code, _, err = intrinsics_cli(folder, "squares=7x5,square=0.04,marker=0.03", tmp_path / "c.yaml", capsys)
    [line] = err.strip().splitlines()
    assert code == 2 and line.startswith("handeye: calibration needs at least 4 views of the board, 0 of 4")
    assert "is the board dict=DICT_4X4_50?" in line


def test_an_image_without_markers_says_only_no_board() -> None:
    find = CharucoBoardSpec(7, 5, 0.04, 0.03).corner_finder()
    assert find(np.full((TRUTH.height, TRUTH.width), 160, np.uint8)) == "no board seen"


# -- chessboard -----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def chessboard_views() -> list[np.ndarray]:
    camera, rng = truth_camera(), np.random.default_rng(6)
    px_per_square, margin_px = 60, 30
    image = CHESSBOARD.image(px_per_square, margin_px)
    # the board frame's origin is the first inner corner, one square in from the board's edge
    to_px = board_px_from_m(px_per_square, CHESSBOARD.square_m, margin_px - 0.5 + px_per_square)
    centre_board_m = (
        np.array([CHESSBOARD.corners_x - 1, CHESSBOARD.corners_y - 1, 0]) * CHESSBOARD.square_m / 2
    )
    poses = camera.view_poses(centre_board_m, 12, seed=5, distance_m=(0.5, 0.75))
    return [noisy(camera.render(image, to_px, R, t), rng) for R, t in poses]


def test_a_chessboard_set_calibrates(chessboard_views: list[np.ndarray]) -> None:
    fit = calibrate_intrinsics(chessboard_views, CHESSBOARD)
    assert fit.views_used == tuple(range(12))
    assert set(fit.corners_used) == {CHESSBOARD.corners_x * CHESSBOARD.corners_y}
    assert_focal_within(fit.intrinsics, 0.005)
    assert np.allclose(fit.intrinsics.camera_matrix[:2, 2], TRUTH.camera_matrix[:2, 2], atol=3.0)
    assert fit.rms_px < 0.3 and fit.legacy_views == ()


def test_a_view_with_part_of_the_chessboard_is_left_out(chessboard_views: list[np.ndarray]) -> None:
    cut = chessboard_views[3].copy()
    cut[:, : TRUTH.width // 2] = 160
    fit = calibrate_intrinsics([*chessboard_views[:3], cut, *chessboard_views[4:8]], CHESSBOARD)
    [rejected] = fit.views_rejected
    assert rejected.index == 3
    assert rejected.reason == "no chessboard of 9x6 inner corners seen (the whole board must be in the image)"


def test_the_cli_calibrates_a_chessboard(chessboard_views: list[np.ndarray], tmp_path: Path, capsys) -> None:
    folder = write_folder(tmp_path / "chess", chessboard_views)
    out = tmp_path / "c.yaml"
    code, answer, _ = intrinsics_cli(folder, "kind=chessboard,corners=9x6,square=0.025", out, capsys)
    assert code == 0 and answer is not None
    assert answer["board"] == "chessboard" and answer["views_used"] == 12 and answer["legacy_layout"] is False
    assert_focal_within(Intrinsics.load(out), 0.005)


def test_the_chessboard_image_has_its_squares_on_pixel_edges() -> None:
    image = CHESSBOARD.image(40, 20)
    assert image.shape == (7 * 40 + 40, 10 * 40 + 40)
    assert image[:20].min() == image[:, :20].min() == 255  # the margin
    for row in range(7):
        for col in range(10):
            square = image[20 + 40 * row : 60 + 40 * row, 20 + 40 * col : 60 + 40 * col]
            assert set(np.unique(square)) == {0 if (row + col) % 2 == 0 else 255}
    found, corners_px = cv2.findChessboardCornersSB(image, (9, 6))
    assert found and len(corners_px) == 54


# -- the spec -------------------------------------------------------------------------------------


def test_parse_board_reads_every_kind() -> None:
    assert parse_board("squares=7x5,square=0.04,marker=0.03") == CharucoBoardSpec(7, 5, 0.04, 0.03)
    assert parse_board("kind=charuco,squares=7x6,square=0.04,marker=0.03,legacy=true") == LEGACY
    assert parse_board("squares=7x6,square=0.04,marker=0.03,legacy=no") == CharucoBoardSpec(7, 6, 0.04, 0.03)
    assert parse_board("kind=chessboard, corners=9x6, square=0.025") == CHESSBOARD


@pytest.mark.parametrize(
    ("text", "complaint", "form"),
    [
        (
            "squares=7x6,square=0.04,marker=0.03,legacy=maybe",
            "legacy must be true or false, got 'maybe'",
            SPEC_FORMAT,
        ),
        ("corners=9x6,square=0.025", "unknown key 'corners'", SPEC_FORMAT),
        (
            "kind=box,squares=7x5,square=0.04,marker=0.03",
            "kind must be charuco or chessboard, got 'box'",
            SPEC_FORMAT,
        ),
        ("kind=chessboard,corners=9x6", "missing square", CHESSBOARD_FORMAT),
        ("kind=chessboard,corners=9x6,square=0.025,marker=0.02", "unknown key 'marker'", CHESSBOARD_FORMAT),
        (
            "kind=chessboard,corners=2x6,square=0.025",
            "corners_x must be a whole number of inner corners",
            CHESSBOARD_FORMAT,
        ),
        (
            "kind=chessboard,corners=9by6,square=0.025",
            "corners must be <X>x<Y> whole numbers",
            CHESSBOARD_FORMAT,
        ),
        (
            "kind=chessboard,corners=9x6,square=-1",
            "square_m must be a positive length in metres",
            CHESSBOARD_FORMAT,
        ),
    ],
)
def test_parse_board_says_what_is_wrong(text: str, complaint: str, form: str) -> None:
    with pytest.raises(ValueError, match=complaint) as raised:
        parse_board(text)
    assert str(raised.value).endswith(f"; the format is {form}")


def test_the_charuco_format_points_to_the_chessboard() -> None:
    assert CHESSBOARD_FORMAT in SPEC_FORMAT and "legacy=true" in SPEC_FORMAT
