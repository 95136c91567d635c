"""Where the needle tip is on the tool's markers, by a pivot calibration the robot makes itself.

The arm turns the tool about its tip (the tool centre point its controller knows, the needle's
``tool_offset_m``) through a cone of orientations while the tip stays at one point, and the camera
takes a sighting at each: every tool marker's corners then fit one tip offset on the tool's plate
(:mod:`services.vision.pivot_bundle`). No truth is used, only robot moves and frames; on a
real cell the same loop runs with the tip resting in a divot (or by hand-guiding the tool with
``handeye vision tip-offset --camera files:...`` on the recorded frames).

Why the arm pivots on its own tool centre point: the tip's offset on the *flange* is what the
controller and the service already use (``tool_offset_m``); what no one knows is where the
markers sit around it, which is what this finds. An error in ``tool_offset_m`` moves the tip
during the pivot and shows in the residual.

:func:`session_tip_offsets` is what ``handeye drive`` does with it: the tip from a file when one is
given, else by this pivot, set on the cell's camera with its sigmas.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy.spatial.transform import Rotation

from services.cell.cameras import MarkerCamera
from services.cell.cells import DriveCell, VisionOptions
from services.cell.model_geometry import ModelGeometry
from services.cell.protocol import Robot
from services.robot import kinematics
from services.robot.arms import UR10, Arm
from services.vision.frames import FrameError
from services.vision.markers import detect
from services.vision.pivot import PivotError
from services.vision.pivot_bundle import BundlePivotFit, PivotView, fit_pivot_bundle, load_tip_offsets

# A cone of tilts around the needle-down orientation, and turns about the needle: enough spread
# for the offset along every axis, small enough that the plates keep facing the camera.
TILT_DEG = 20.0
TURN_DEG = 20.0
AZIMUTHS = 8


@dataclass(frozen=True)
class TipOffsets:
    """The pivot fit of every tool marker; the robot moves made and the poses sighted."""

    fit: BundlePivotFit
    moves: int
    poses: int


def pivot_orientations(
    tilt_deg: float = TILT_DEG, turn_deg: float = TURN_DEG, azimuths: int = AZIMUTHS
) -> list[np.ndarray]:
    """Tool orientations ``R_base_tool``: needle down, then tilted by ``tilt_deg`` towards
    ``azimuths`` directions in turn (neighbours a small move apart), each turned about the needle
    by +-``turn_deg`` alternately, and needle down again."""
    down = kinematics.R_BASE_TOOL_DOWN
    orientations = [down]
    for k in range(azimuths):
        azimuth = 2 * np.pi * k / azimuths
        axis = np.array([np.cos(azimuth), np.sin(azimuth), 0.0])  # a horizontal axis in the base frame
        tilt = Rotation.from_rotvec(np.radians(tilt_deg) * axis).as_matrix()
        turn = Rotation.from_euler("z", (turn_deg if k % 2 else -turn_deg), degrees=True).as_matrix()
        orientations.append(tilt @ down @ turn)
    orientations.append(down)
    return orientations


def calibrate_tip_offsets(
    robot: Robot,
    camera: MarkerCamera,
    pivot_base_m: ArrayLike,
    q_near_rad: ArrayLike,
    tool_offset_m: ArrayLike = kinematics.TOOL_OFFSET_M,
    orientations: list[np.ndarray] | None = None,
    arm: Arm = UR10,
) -> TipOffsets:
    """Pivot the tool about its tip at ``pivot_base_m`` (base frame) and fit every tool marker's
    tip offset. ``q_near_rad`` picks the IK branch (the model's home joints), ``arm`` solves it
    (the model's, nominal: the pivot needs the tip still, to the arm's repeatability, not its
    accuracy). Raises PivotError when a tool marker was seen in too few poses or its poses do not
    agree."""
    views: list[PivotView] = []
    q = np.asarray(q_near_rad, float)
    moves = 0
    for R_base_tool in orientations or pivot_orientations():
        q = kinematics.ik(pivot_base_m, q, R_base_tool=R_base_tool, tool_offset_m=tool_offset_m, arm=arm)
        robot.movej(q)
        moves += 1
        views.append(pivot_view([camera.source.grab() for _ in range(camera.settings.frames)], camera))
    return TipOffsets(fit_views(views, camera), moves, len(views))


def tip_offsets_from_frames(camera: MarkerCamera) -> TipOffsets:
    """The pivot from a recording: every frame of ``camera``'s source one view (the tool turned
    by hand about its tip in a divot, a frame taken at each pose), until the source runs out."""
    views = []
    while True:
        try:
            frame = camera.source.grab()
        except FrameError:
            break
        views.append(pivot_view([frame], camera))
    return TipOffsets(fit_views(views, camera), 0, len(views))


def pivot_view(frames: list[np.ndarray], camera: MarkerCamera) -> PivotView:
    """One pivot pose's tool markers: corners and pose averaged over the frames that saw each."""
    setup = camera.setup
    found = [detect(frame, setup.dictionary, camera.intrinsics, setup.sides_m) for frame in frames]
    corners, poses = {}, {}
    need = camera.settings.required(len(frames))
    for marker in setup.tool:
        seen = [f[marker.id] for f in found if marker.id in f]
        if len(seen) >= need:
            corners[marker.id] = np.mean([o.corners_n for o in seen], axis=0)
            poses[marker.id] = _mean_pose([(o.R_cam_marker, o.t_cam_marker_m) for o in seen])
    return PivotView(corners, poses)


def fit_views(views: list[PivotView], camera: MarkerCamera) -> BundlePivotFit:
    seen_in = {m.id: sum(m.id in v.poses for v in views) for m in camera.setup.tool}
    if max(seen_in.values(), default=0) < 4:
        raise PivotError(
            f"the tool markers were seen in {seen_in} of {len(views)} pivot poses (by id); at least 4 "
            "are needed: turn the tool's markers towards the camera or pivot where they are in view"
        )
    focal_px = 0.5 * (camera.intrinsics.fx + camera.intrinsics.fy)
    return fit_pivot_bundle(views, camera.setup.tool, focal_px)


def _mean_pose(poses: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """The mean of a few nearly equal poses: the rotations' chordal mean, the translations' mean."""
    R = Rotation.from_matrix(np.array([p[0] for p in poses])).mean().as_matrix()
    return R, np.mean([p[1] for p in poses], axis=0)


def session_tip_offsets(
    cell: DriveCell, robot: Robot, geometry: ModelGeometry, arm: Arm, vision: VisionOptions, dry_run: bool
) -> dict[str, Any]:
    """A ``handeye drive`` session's needle tip on the tool's markers, set on the cell's camera:
    from ``vision.tip_offset``'s file, or by a pivot at the model's box centre (its poses solved,
    and its flange poses computed, on ``arm``). Returns the report's tip-offset keys (the pivot's
    moves, the offsets' sigmas and, on a simulated cell, their errors by its truth)."""
    assert isinstance(cell.camera, MarkerCamera)
    camera = cell.camera
    if vision.tip_offset is not None:
        loaded = load_tip_offsets(vision.tip_offset)
        offsets, sigmas_m = loaded.offsets_marker_m, loaded.sigmas_marker_m
        source, pivot_moves = str(vision.tip_offset), 0
    elif dry_run:
        raise ValueError("a dry run cannot find the tip offset (the arm must pivot): give --tip-offset")
    else:
        before = getattr(robot, "moves", 0)
        result = calibrate_tip_offsets(
            robot, camera, geometry.box_centre_m, geometry.home_joints_rad, arm=arm
        )
        offsets = result.fit.tip_offsets_marker_m
        sigmas_m = {i: s / 1000.0 for i, s in result.fit.tip_offset_sigma_mm.items()}
        source, pivot_moves = "pivot", getattr(robot, "moves", 0) - before
    # The offset's error is the same in every sighting: the tip's covariance carries it.
    camera.setup = camera.setup.with_tip_offsets(offsets, sigmas_m)
    sigma = {str(i): (1000.0 * s).round(4).tolist() for i, s in sigmas_m.items()}
    truth = cell.true_tip_offsets()
    errors = (
        None
        if truth is None
        else {str(i): float(np.linalg.norm(o - truth[i]) * 1e3) for i, o in offsets.items()}
    )
    return {
        "tip_offset_source": source,
        "tip_offset_moves": pivot_moves,
        "tip_offset_sigma_mm": sigma,
        "tip_offset_error_mm": errors,
        "frames_per_sighting": camera.settings.frames,
    }
