"""What a plate's corners leave undecided, and what a cell's knowledge decides (issue 31): a plate
facing the camera has two poses, and its point's covariance covers both; sightings that share the
tool's rotation fix its tilt together; a still target's sightings add up; a plate that moved
starts its track again. Corners here are exact projections plus Gaussian noise, so the truth is
known to the last bit; the edges that make corners are tested on images below."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from services.vision.intrinsics import Intrinsics
from services.vision.markers import detect, object_corners_m, planar_poses
from services.vision.plate import PlateView, fit_views
from services.vision.plate_track import PlateTrack
from services.vision.setup import MarkerSpec
from services.vision.sighting import CLIPPED_SHARE

F_PX = 830.0  # a 1280 x 960 camera with a 60 degree vertical field of view
NOISE_PX, FLOOR_PX = 0.02, 0.0
# The tool's plate of docs/robot.md: two 6 cm markers 14 cm apart, the tip 10 cm behind and 5 cm below.
TOOL = (MarkerSpec(2, 0.06, (0.07, -0.05, -0.10)), MarkerSpec(3, 0.06, (-0.07, -0.05, -0.10)))
CHI2_99 = float(chi2.ppf(0.99, 3))


def facing(p_cam_m: np.ndarray, tilt_deg: float, azimuth_deg: float) -> np.ndarray:
    """A plate at ``p_cam_m`` facing the camera, turned by ``tilt_deg`` about an axis in it."""
    toward = -p_cam_m / np.linalg.norm(p_cam_m)
    x = np.cross((0.0, -1.0, 0.0), toward)
    x /= np.linalg.norm(x)
    a = np.radians(azimuth_deg)
    turn = Rotation.from_rotvec(np.radians(tilt_deg) * np.array([np.cos(a), np.sin(a), 0.0])).as_matrix()
    return np.column_stack([x, np.cross(toward, x), toward]) @ turn


def view(
    R: np.ndarray,
    tip_cam_m: np.ndarray,
    rng: np.random.Generator,
    specs=TOOL,
    noise_px: float = NOISE_PX,
    floor_px: float = FLOOR_PX,
    R_seen: np.ndarray | None = None,
) -> PlateView:
    """The plate's corners seen with ``noise_px`` of noise (and said to have ``floor_px`` of floor),
    and its markers' planar poses moved to the plate's origin as the start poses (what
    PlateView.of makes of a detector's observations); ``R_seen``: the corners drawn as if the plate
    were turned so about its markers' centre (an error every view shares)."""
    corners, starts = [], []
    centre = -np.mean([spec.offset for spec in specs], axis=0)  # the markers' centre, plate frame
    R_seen = R if R_seen is None else R_seen
    for spec in specs:
        obj = object_corners_m(spec.side_m) - spec.offset
        p = (obj - centre) @ R_seen.T + R @ centre + tip_cam_m
        seen = p[:, :2] / p[:, 2:3] + rng.normal(0.0, noise_px / F_PX, (4, 2))
        corners.append(seen)
        starts += [(R_m, R_m @ spec.offset + t_m) for R_m, t_m in planar_poses(seen, spec.side_m) or ()]
    n = 4 * len(specs)
    return PlateView(
        obj_m=np.vstack([object_corners_m(spec.side_m) - spec.offset for spec in specs]),
        img_n=np.vstack(corners),
        sigma_n=np.full(n, np.hypot(noise_px, floor_px) / F_PX),
        starts=tuple(starts),
        marker_ids=tuple(spec.id for spec in specs),
        floor_n=np.full(n, floor_px / F_PX),
    )


def test_a_plate_facing_the_camera_has_a_tip_covariance_that_covers_it():
    """The tool's plate of docs/robot.md facing the camera (0-4 degrees) at 1.9 m: its tilt is
    barely fixed and the tip 11 cm from it is ~1 mm off; the covariance says so."""
    rng = np.random.default_rng(0)
    tip = np.array([0.05, 0.02, 1.9])
    d2 = []
    for _ in range(300):
        fit = fit_views([view(facing(tip, rng.uniform(0, 4), rng.uniform(0, 360)), tip, rng)], "pose")
        assert fit is not None
        mean, cov = fit.point()
        d2.append((mean - tip) @ np.linalg.solve(cov, mean - tip))
    assert np.mean(np.array(d2) <= CHI2_99) >= 0.97, np.percentile(d2, [50, 99])


def test_one_marker_facing_the_camera_has_two_poses_and_the_tip_covers_both():
    """One marker facing the camera: the other tilt fits almost as well, and the tip's covariance
    is the mixture of both poses, wider than the better one's own."""
    rng = np.random.default_rng(1)
    tip = np.array([0.05, 0.02, 1.9])
    fit = fit_views([view(facing(tip, 2.0, 40.0), tip, rng, TOOL[:1])], "pose")
    assert fit is not None and len(fit.poses) == 2 and fit.weights.min() > 0.01
    mean, cov = fit.point()
    assert np.trace(cov) > 1.5 * np.trace(fit.best.cov_t[-1] * fit.misfit)
    assert (mean - tip) @ np.linalg.solve(cov, mean - tip) <= CHI2_99


def test_sightings_that_share_the_tools_rotation_fix_its_tilt_together():
    """Ten sightings of a plate facing the camera at one tool orientation: each tip from its own
    corners is millimetres off across the line of sight (its 10 cm lever times the tilt); fitted
    together, the tilt has all forty corners behind it."""
    rng = np.random.default_rng(1)
    R = facing(np.array([0.0, 0.0, 1.9]), 2.0, 30.0)
    tips = np.array([0.0, 0.0, 1.9]) + rng.uniform(-0.1, 0.1, (10, 3))
    views = [view(R, tip, rng) for tip in tips]
    lone = [fit_views([v], "pose").point()[0] for v in views]  # type: ignore[union-attr]
    track = PlateTrack("rotation")
    tracked = [track.fit_with(v).point()[0] for v in views]  # type: ignore[union-attr]
    lone_mm = np.linalg.norm(np.array(lone) - tips, axis=1) * 1e3
    tracked_mm = np.linalg.norm(np.array(tracked[5:]) - tips[5:], axis=1) * 1e3
    assert track.restarts == 0 and len(track.views) == 10
    assert np.median(tracked_mm) < 0.5 * np.median(lone_mm[5:]), (lone_mm, tracked_mm)


def test_views_that_share_the_tools_rotation_share_its_floor_too():
    """The floor is what no averaging removes (the print's geometry, the light along an edge), and a
    plate turned the same way has it the same in every view. Ten sightings of the tool at one
    orientation whose corners all carry one tilt error, two of one view's floor sigmas: fitted
    together, their tip is inside its 99 % ellipsoid, as one view's is. Counted as ten independent
    errors, the floors let the track grow sure of the wrong tilt (d^2 ~ 40 here)."""
    rng = np.random.default_rng(2)
    centre = np.array([0.0, 0.0, 1.9])
    R = facing(centre, 15.0, 30.0)
    one = fit_views([view(R, centre, rng, noise_px=0.0, floor_px=0.02)], "pose")
    assert one is not None
    variances, axes = np.linalg.eigh(one.best.cov_w)
    R_seen = Rotation.from_rotvec(2.0 * np.sqrt(variances[-1]) * axes[:, -1]).as_matrix() @ R
    tips = centre + rng.uniform(-0.1, 0.1, (10, 3))
    track = PlateTrack("rotation")
    fits = [track.fit_with(view(R, tip, rng, noise_px=0.005, floor_px=0.02, R_seen=R_seen)) for tip in tips]
    assert track.restarts == 0 and len(track.views) == 10
    mean, cov = fits[-1].point()  # type: ignore[union-attr]
    assert np.linalg.norm(mean - tips[-1]) > 0.3e-3  # the shared tilt is there to be covered
    assert (mean - tips[-1]) @ np.linalg.solve(cov, mean - tips[-1]) <= CHI2_99


def test_a_still_targets_sightings_add_up_and_a_moved_one_starts_again():
    rng = np.random.default_rng(2)
    target = np.array([-0.1, 0.05, 1.7])
    specs = (MarkerSpec(0, 0.06, (0.15, 0.12, 0.0)), MarkerSpec(1, 0.06, (-0.15, 0.12, 0.0)))
    R = facing(target, 20.0, 80.0)
    track = PlateTrack("pose")
    covs = [track.fit_with(view(R, target, rng, specs)).point()[1] for _ in range(6)]  # type: ignore[union-attr]
    assert np.trace(covs[-1]) < 0.3 * np.trace(covs[0])  # six sightings: about a sixth
    moved = track.fit_with(view(R, target + [0.004, 0.0, 0.0], rng, specs))
    assert moved is not None and track.restarts == 1  # 4 mm across is far beyond the noise
    np.testing.assert_allclose(moved.point()[0], target + [0.004, 0.0, 0.0], atol=5e-4)


def test_a_tool_plate_that_turned_on_its_bracket_starts_its_track_again():
    rng = np.random.default_rng(3)
    tip = np.array([0.0, 0.0, 1.6])
    R = facing(tip, 25.0, 10.0)
    track = PlateTrack("rotation")
    for _ in range(4):
        track.fit_with(view(R, tip + rng.uniform(-0.05, 0.05, 3), rng))
    turned = Rotation.from_euler("y", 3, degrees=True).as_matrix() @ R
    track.fit_with(view(turned, tip, rng))
    assert track.restarts == 1 and len(track.views) == 1


# -- edges on images -----------------------------------------------------------------------------

W, H = 640, 480
K = Intrinsics.pinhole(800, 800, (W - 1) / 2, (H - 1) / 2, W, H, (0, 0, 0, 0, 0))
_CELL = 120  # the printed marker's high-resolution pixels per cell


def marker_image(
    cell_px: float, x0: float, y0: float, blur_px: float, rng, black=0.0, white=255.0, noise=1.0
):
    """A DICT_4X4_50 marker 0 upright at (x0, y0), ``cell_px`` a cell, imaged by area sampling
    (16x16 samples a pixel), then blurred and noised: exact, where a render's rasteriser is not.
    Returns the frame and the black square's true corners (px)."""
    aruco = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    printed = cv2.aruco.generateImageMarker(aruco, 0, 6 * _CELL)
    printed = cv2.copyMakeBorder(printed, _CELL, _CELL, _CELL, _CELL, cv2.BORDER_CONSTANT, value=255)
    printed = (black + (white - black) * printed.astype(np.float32) / 255).astype(np.float32)
    ss, scale = 16, cell_px / _CELL
    M = np.array([[scale * ss, 0, x0 * ss], [0, scale * ss, y0 * ss]])
    fine = cv2.warpAffine(printed, M, (W * ss, H * ss), flags=cv2.INTER_LINEAR, borderValue=0.8 * white)
    image = cv2.GaussianBlur(cv2.resize(fine, (W, H), interpolation=cv2.INTER_AREA), (0, 0), blur_px)
    frame = np.clip(np.rint(image + rng.normal(0, noise, image.shape)), 0, 255).astype(np.uint8)
    e0, e1 = _CELL - 0.5, 7 * _CELL - 0.5
    square = np.array([[e0, e0], [e1, e0], [e1, e1], [e0, e1]]) * scale * ss + np.array([x0, y0]) * ss
    return frame, (square + 0.5) / ss - 0.5


@pytest.mark.parametrize("blur_px", [0.5, 0.9])
def test_an_edge_along_the_pixel_grid_is_located_to_hundredths_of_a_pixel(blur_px):
    """A marker upright and facing the camera has its edges along the pixel rows and columns, where
    a centroid window about the gradient's peak sample cut the interpolated gradient unevenly: 0.15
    px of error at 0.5 px of blur, 0.26 at 0.9 (issue 31's scenes: millimetres of depth)."""
    rng = np.random.default_rng(4)
    errors = []
    for _ in range(12):
        frame, true = marker_image(
            rng.uniform(4.0, 7.0), 300 + rng.uniform(0, 1), 200 + rng.uniform(0, 1), blur_px, rng
        )
        found = detect(frame, "DICT_4X4_50", K, {0: 0.06})
        errors.append(np.linalg.norm(found[0].corners_px - true, axis=1).mean())
    assert np.median(errors) < 0.03 and max(errors) < 0.08, errors


def test_a_marker_with_an_edge_under_something_is_left_out():
    rng = np.random.default_rng(5)
    frame, true = marker_image(5.0, 300.2, 200.7, 0.6, rng)
    assert 0 in detect(frame, "DICT_4X4_50", K, {0: 0.06})
    covered = frame.copy()
    top = int(true[0, 1])
    covered[top - 6 : top + 2, int(true[0, 0]) - 8 : int(true[1, 0]) + 8] = (
        60  # a dark board over the top edge
    )
    assert 0 not in detect(covered, "DICT_4X4_50", K, {0: 0.06})


def test_a_black_border_clipped_at_black_is_said():
    """In a dark image the sensor's noise is cut at 0 on the black: it no longer averages to the
    black, every edge moves towards the white, and a sighting widens the marker's floor."""
    rng = np.random.default_rng(6)
    dark, _ = marker_image(5.0, 300.3, 200.4, 0.6, rng, black=1.0, white=45.0, noise=2.0)
    lit, _ = marker_image(5.0, 300.3, 200.4, 0.6, rng, black=12.0, white=200.0, noise=2.0)
    assert detect(dark, "DICT_4X4_50", K, {0: 0.06})[0].clipped_share > CLIPPED_SHARE
    assert detect(lit, "DICT_4X4_50", K, {0: 0.06})[0].clipped_share == 0.0
