"""The per-view rule of services.vision.board_fit: each view's reprojection RMS, the views that do
not fit named and left out, the fit run again without them.

Two of fourteen views are shaken: the camera turned by 5 milliradians at 90 Hz as a rolling
shutter read its rows, and blurred over each row's exposure (``synthetic_views.shaken``), as a
hand-held view taken on the move is. Their corners fit no one pose of the board.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from handeye.cli import main
from services.vision.board_fit import OUTLIER_FACTOR, OUTLIER_FLOOR_PX, OUTLIER_RULE
from services.vision.charuco import CharucoBoardSpec, IntrinsicsFit, calibrate_intrinsics
from tests.services.vision.synthetic_views import TRUTH, board_px_from_m, noisy, shaken, truth_camera

BOARD = CharucoBoardSpec(7, 5, 0.04, 0.03)
BOARD_SPEC = "squares=7x5,square=0.04,marker=0.03"
PX_PER_SQUARE, MARGIN_PX = 120, 40
CENTRE_BOARD_M = np.array([0.14, 0.10, 0.0])
N_VIEWS = 14
SHAKEN = (4, 9)
SHAKE_RAD = 0.005 * np.array([1.0, -0.6, 0.3])
SHAKE_HZ, EXPOSURE_S, READOUT_S = 90.0, 0.002, 0.03


@pytest.fixture(scope="module")
def views() -> list[np.ndarray]:
    camera, rng = truth_camera(), np.random.default_rng(11)
    board_image = BOARD.image(PX_PER_SQUARE, MARGIN_PX)
    to_px = board_px_from_m(PX_PER_SQUARE, BOARD.square_m, MARGIN_PX - 0.5)
    images = []
    for i, (R, t) in enumerate(camera.view_poses(CENTRE_BOARD_M, N_VIEWS, seed=3)):
        if i in SHAKEN:
            sign = 1 if i == SHAKEN[0] else -1
            motion = shaken(R, t, sign * SHAKE_RAD, SHAKE_HZ)
            images.append(
                noisy(camera.render_moving(board_image, to_px, motion, EXPOSURE_S, READOUT_S, 3), rng)
            )
        else:
            images.append(noisy(camera.render(board_image, to_px, R, t), rng))
    return images


@pytest.fixture(scope="module")
def fit(views: list[np.ndarray]) -> IntrinsicsFit:
    return calibrate_intrinsics(views, BOARD)


def focal_error(fit: IntrinsicsFit) -> float:
    """The worse of fx's and fy's relative errors."""
    return max(abs(fit.intrinsics.fx / TRUTH.fx - 1), abs(fit.intrinsics.fy / TRUTH.fy - 1))


def test_the_shaken_views_are_named_and_left_out(fit: IntrinsicsFit) -> None:
    assert fit.views_seen == tuple(range(N_VIEWS))
    assert fit.views_dropped == SHAKEN
    assert fit.views_used == tuple(i for i in range(N_VIEWS) if i not in SHAKEN)
    assert [view.index for view in fit.views_rejected] == list(SHAKEN)
    for view in fit.views_rejected:
        assert view.reason.startswith("reprojection RMS ") and "above the limit" in view.reason
    rms = dict(zip(fit.views_seen, fit.views_seen_rms_px, strict=True))
    median = float(np.median(fit.views_seen_rms_px))
    assert fit.rms_limit_px == max(OUTLIER_FACTOR * median, OUTLIER_FLOOR_PX)
    assert all(rms[i] > fit.rms_limit_px for i in SHAKEN)
    assert all(rms[i] <= fit.rms_limit_px for i in fit.views_used)
    assert {i for i, _ in fit.worst_views(2)} == set(SHAKEN)
    assert max(fit.per_view_rms_px) < 0.5


def test_leaving_them_out_is_the_fit_of_the_sharp_views_and_better(
    views: list[np.ndarray], fit: IntrinsicsFit
) -> None:
    kept = calibrate_intrinsics(views, BOARD, keep_all_views=True)
    assert kept.views_used == tuple(range(N_VIEWS)) and kept.views_dropped == () and kept.rms_limit_px is None
    assert kept.views_seen_rms_px == kept.per_view_rms_px
    sharp = calibrate_intrinsics([v for i, v in enumerate(views) if i not in SHAKEN], BOARD)
    assert np.allclose(fit.intrinsics.camera_matrix, sharp.intrinsics.camera_matrix, rtol=1e-9)
    assert focal_error(fit) < 0.005
    assert focal_error(fit) < focal_error(kept) / 2
    assert kept.rms_px > 2 * fit.rms_px


def test_a_rule_that_would_leave_too_few_views_is_refused(views: list[np.ndarray]) -> None:
    few = [views[0], views[1], views[2], views[SHAKEN[0]], views[SHAKEN[1]]]
    with pytest.raises(ValueError) as raised:
        calibrate_intrinsics(few, BOARD)
    message = str(raised.value)
    assert message.startswith("image 3, image 4 do not fit the others (reprojection RMS above ")
    assert OUTLIER_RULE in message and message.endswith("or keep them all (--keep-all-views)")
    assert calibrate_intrinsics(few, BOARD, keep_all_views=True).views_used == (0, 1, 2, 3, 4)


def test_the_cli_names_each_views_rms_and_the_views_it_left_out(
    views: list[np.ndarray], tmp_path: Path, capsys
) -> None:
    folder = tmp_path / "board"
    folder.mkdir()
    names = [folder / f"view_{i:02d}.png" for i in range(N_VIEWS)]
    for name, view in zip(names, views, strict=True):
        assert cv2.imwrite(str(name), view)
    argv = [
        "vision",
        "intrinsics",
        "--images",
        str(folder),
        "--board",
        BOARD_SPEC,
        "--out",
        str(tmp_path / "c.yaml"),
    ]
    assert main(argv) == 0
    captured = capsys.readouterr()
    answer = json.loads(captured.out.strip().splitlines()[-1])
    shaken_names = [str(names[i]) for i in SHAKEN]
    assert answer["views_dropped"] == shaken_names
    assert {view["image"] for view in answer["worst_views"][:2]} == set(shaken_names)
    assert answer["views_used"] == N_VIEWS - 2 and answer["outlier_rule"] == OUTLIER_RULE
    assert [view["image"] for view in answer["views"]] == [str(name) for name in names]
    for i, view in enumerate(answer["views"]):
        assert (view["rms_px"] > answer["rms_limit_px"]) == (i in SHAKEN)
        assert (view["left_out"] is not None) == (i in SHAKEN)
    for shaken_name in shaken_names:
        assert f"left out {shaken_name}: reprojection RMS " in captured.err
    assert abs(answer["fx"] / TRUTH.fx - 1) < 0.005

    assert main([*argv, "--keep-all-views"]) == 0
    answer = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert answer["views_used"] == N_VIEWS and answer["views_dropped"] == []
    assert answer["rms_limit_px"] is None and answer["outlier_rule"] == "off (--keep-all-views)"


def test_the_help_says_the_rule_the_code_applies(capsys) -> None:
    with pytest.raises(SystemExit):
        main(["vision", "intrinsics", "--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    assert f"max({OUTLIER_FACTOR:g} x the median view's, {OUTLIER_FLOOR_PX:g} px)" in help_text
