"""``handeye vision ...`` and the camera flags of ``handeye drive``: the camera side of a real cell.

    handeye vision intrinsics --images calib/ --board squares=7x5,square=0.04,marker=0.03 --out cam.yaml
    handeye vision intrinsics --images calib/ --board kind=chessboard,corners=9x6,square=0.025 --out cam.yaml
    handeye vision tip-offset --camera opencv:0 --robot ur-rtde:10.0.0.2 --markers markers.yaml \\
        --intrinsics cam.yaml --out tip.yaml
    handeye vision check --camera opencv:0 --markers markers.yaml --intrinsics cam.yaml --out check.png
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from handeye.arguments import Command, out_file

_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def add_camera_arguments(parser: argparse.ArgumentParser, robot: bool = True) -> None:
    """The flags that pick and configure a cell's camera (and robot), shared by drive and vision."""
    from services.cell.choices import CAMERA_FORMS, RENDERED_FOVY_DEG, ROBOT_FORMS

    parser.add_argument("--camera", default="sim", help="the camera: " + "; ".join(CAMERA_FORMS))
    if robot:
        parser.add_argument("--robot", default="sim", help="the robot: " + "; ".join(ROBOT_FORMS))
    parser.add_argument(
        "--markers", type=Path, help="marker setup YAML (ids, sizes, the target point's offsets)"
    )
    parser.add_argument(
        "--intrinsics",
        type=Path,
        help="camera intrinsics, OpenCV FileStorage (YAML or XML) or ROS camera_info YAML",
    )
    parser.add_argument("--frames", type=int, default=4, help="frames averaged into one sighting")
    parser.add_argument(
        "--depth", action="store_true", help="realsense: read its aligned depth at each marker too (a check)"
    )
    parser.add_argument(
        "--image-size",
        default="1280x960",
        help="rendered camera: WIDTHxHEIGHT in pixels (the test suite uses small ones)",
    )
    parser.add_argument(
        "--fov-deg", type=float, default=RENDERED_FOVY_DEG, help="rendered camera: vertical field of view"
    )
    parser.add_argument(
        "--lens",
        default="-0.08,0.02,0,0,0",
        help="rendered camera: OpenCV distortion k1,k2,p1,p2,k3 applied to its images",
    )
    parser.add_argument(
        "--image-noise", type=float, default=2.0, help="rendered camera: per-pixel noise, grey levels"
    )


def vision_options(args: argparse.Namespace, tip_offset: Path | None = None) -> Any:
    """The VisionOptions the camera flags describe (a bad value raises ValueError naming its flag)."""
    from services.cell.cells import VisionOptions
    from services.cell.scene import RenderSettings

    try:
        width, height = (int(v) for v in args.image_size.lower().split("x"))
    except ValueError:
        raise ValueError(
            f"--image-size must be WIDTHxHEIGHT, e.g. 1280x960, got {args.image_size!r}"
        ) from None
    try:
        lens = tuple(float(v) for v in args.lens.split(","))
    except ValueError:
        raise ValueError(
            f"--lens must be comma-separated numbers k1,k2,p1,p2,k3, got {args.lens!r}"
        ) from None
    for flag, path in (
        ("--markers", args.markers),
        ("--intrinsics", args.intrinsics),
        ("--tip-offset", tip_offset),
    ):
        if path is not None and not path.is_file():
            raise ValueError(f"{flag} {path}: no such file")
    _read_files(args.markers, args.intrinsics, tip_offset)
    if not 1 <= args.frames <= 1000:
        raise ValueError(f"--frames must be 1-1000, got {args.frames}")
    render = RenderSettings(width, height, args.fov_deg, lens, args.image_noise)
    return VisionOptions(args.markers, args.intrinsics, tip_offset, args.frames, render, args.depth)


def _read_files(markers: Path | None, intrinsics: Path | None, tip_offset: Path | None) -> None:
    """Each file read once now, so that a bad one is its one-line error (naming the file and the
    field) before any work: a cell opened, a service asked, a sighting taken. The cell reads them
    again when it opens; they are small."""
    from services.vision.intrinsics import Intrinsics
    from services.vision.pivot_bundle import load_tip_offsets
    from services.vision.setup import MarkerSetup

    if markers is not None:
        MarkerSetup.load(markers)
    if intrinsics is not None:
        Intrinsics.load(intrinsics)
    if tip_offset is not None:
        load_tip_offsets(tip_offset)


def add_vision_command(command: Command) -> None:
    v = command("vision")
    sub = v.add_subparsers(dest="vision_command", required=True, metavar="COMMAND")

    def subcommand(name: str, help: str) -> argparse.ArgumentParser:
        return sub.add_parser(
            name, help=help, description=help, formatter_class=v.formatter_class, allow_abbrev=False
        )

    i = subcommand(
        "intrinsics",
        "intrinsics from images of a ChArUco board or a chessboard: writes the YAML, prints each view's RMS",
    )
    i.add_argument("--images", type=Path, required=True, help="a folder of board images (png, jpg, ...)")
    i.add_argument(
        "--board",
        required=True,
        help="the board: squares=7x5,square=0.04,marker=0.03[,dict=DICT_5X5_100][,legacy=true] (legacy: "
        "the layout before OpenCV 4.6, calib.io's; tried by itself when no corners are found), or "
        "kind=chessboard,corners=9x6,square=0.025 (inner corners)",
    )
    i.add_argument("--out", type=Path, required=True, help="the intrinsics file to write")
    i.add_argument(
        "--format",
        choices=["opencv", "ros"],
        default="opencv",
        help="OpenCV FileStorage (XML for an --out ending in .xml) or ROS camera_info",
    )
    i.add_argument(
        "--keep-all-views",
        action="store_true",
        help="fit every view the board is seen in; by default a view whose reprojection RMS is above "
        "max(3 x the median view's, 1 px) is left out and the rest fitted again",
    )
    i.set_defaults(func=cmd_intrinsics)

    t = subcommand(
        "tip-offset", "the needle tip on the tool's markers, by a pivot calibration: writes the YAML"
    )
    add_camera_arguments(t)
    t.add_argument(
        "--out", type=Path, required=True, help="the tip offset file to write (drive's --tip-offset)"
    )
    t.set_defaults(func=cmd_tip_offset)

    c = subcommand("check", "one sighting from the camera: the frame annotated, the points as JSON")
    add_camera_arguments(c, robot=False)
    c.add_argument(
        "--tip-offset", type=Path, help="the tip offset file (without it the tip is the tool plate's origin)"
    )
    c.add_argument("--out", type=Path, required=True, help="the annotated frame to write (PNG or JPEG)")
    c.set_defaults(func=cmd_check)


def _user_errors(command: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
    """What a camera, a robot or a cell raises becomes one ``handeye: ...`` line and exit 2."""

    def run(args: argparse.Namespace) -> int:
        from services.cell.simulated import CellError
        from services.cell.ur_rtde import RobotError
        from services.vision.frames import FrameError
        from services.vision.sighting import NotSeen

        try:
            return command(args)
        except (NotSeen, FrameError, RobotError, CellError, ImportError) as exc:
            print(f"handeye vision: {exc}", file=sys.stderr)
            return 2

    return run


@_user_errors
def cmd_intrinsics(args: argparse.Namespace) -> int:
    from services.vision.board_fit import OUTLIER_RULE
    from services.vision.charuco import CharucoBoardSpec, calibrate_intrinsics, parse_board

    board = parse_board(args.board)
    out_file("--out", args.out)
    if not args.images.is_dir():
        raise ValueError(f"--images {args.images}: not a folder")
    images = sorted(p for p in args.images.iterdir() if p.suffix.lower() in _IMAGE_SUFFIXES)
    if not images:
        raise ValueError(f"--images {args.images}: no {', '.join(_IMAGE_SUFFIXES)} files")
    fit = calibrate_intrinsics(images, board, keep_all_views=args.keep_all_views)
    fit.intrinsics.save(args.out, args.format)
    left_out = {rejected.index: rejected.reason for rejected in fit.views_rejected}
    for rejected in fit.views_rejected:
        print(f"left out {rejected.name}: {rejected.reason}", file=sys.stderr)
    legacy = bool(fit.legacy_views)  # only a ChArUco board has layouts
    if legacy and isinstance(board, CharucoBoardSpec) and not board.legacy:
        print(
            f"{len(fit.legacy_views)} of {len(fit.views_used)} views read in the legacy ChArUco layout "
            "(OpenCV before 4.6, calib.io): the board is a legacy one (legacy=true in --board says so)",
            file=sys.stderr,
        )
    seen_rms_px = dict(zip(fit.views_seen, fit.views_seen_rms_px, strict=True))
    K = fit.intrinsics.camera_matrix
    print(
        json.dumps(
            {
                "out": str(args.out),
                "rms_px": fit.rms_px,
                "views_used": len(fit.views_used),
                "views_rejected": len(fit.views_rejected),
                "fx": K[0, 0],
                "fy": K[1, 1],
                "cx": K[0, 2],
                "cy": K[1, 2],
                "distortion": fit.intrinsics.distortion.tolist(),
                "board": "charuco" if isinstance(board, CharucoBoardSpec) else "chessboard",
                "legacy_layout": legacy,
                "views": [
                    {"image": str(path), "rms_px": seen_rms_px.get(i), "left_out": left_out.get(i)}
                    for i, path in enumerate(images)
                ],
                "worst_views": [{"image": str(images[i]), "rms_px": rms} for i, rms in fit.worst_views()],
                "views_dropped": [str(images[i]) for i in fit.views_dropped],
                "rms_limit_px": fit.rms_limit_px,
                "outlier_rule": "off (--keep-all-views)" if args.keep_all_views else OUTLIER_RULE,
            }
        )
    )
    return 0


@_user_errors
def cmd_tip_offset(args: argparse.Namespace) -> int:
    from services.cell.tip_offset import calibrate_tip_offsets, tip_offsets_from_frames
    from services.robot import kinematics, workspace
    from services.vision.pivot_bundle import save_tip_offsets

    vision = vision_options(args)
    out_file("--out", args.out)
    if args.camera.startswith("files:"):  # a recording of a pivot made by hand: every image one pose
        args.robot = "none"
    with _opened_cell(args, vision) as (cell, camera):
        if cell.robot is None:
            result = tip_offsets_from_frames(camera)
        elif cell.sim is not None:
            pivot = workspace.home_tip_base_m(3)
            q_near = workspace.home_joints_rad(3)
        else:  # a real arm pivots where its tip is now (jog it to a free point first)
            q_near = cell.robot.joints_rad()
            pivot = kinematics.fk(q_near)[0]
        if cell.robot is not None:
            result = calibrate_tip_offsets(cell.robot, camera, pivot, q_near)
        truth = cell.true_tip_offsets()
    save_tip_offsets(args.out, result.fit)
    fit = result.fit
    print(
        json.dumps(
            {
                "out": str(args.out),
                "moves": result.moves,
                "reprojection_rms_px": fit.reprojection_rms_px,
                "tip_offsets_marker_m": {str(i): o.tolist() for i, o in fit.tip_offsets_marker_m.items()},
                "tip_offset_sigma_mm": {str(i): s.tolist() for i, s in fit.tip_offset_sigma_mm.items()},
                "tip_offset_error_mm": None
                if truth is None
                else {
                    str(i): float(np.linalg.norm(o - truth[i]) * 1e3)
                    for i, o in fit.tip_offsets_marker_m.items()
                },
            }
        )
    )
    return 0


@_user_errors
def cmd_check(args: argparse.Namespace) -> int:
    import cv2

    from services.vision.annotate import annotate
    from services.vision.pivot_bundle import load_tip_offsets

    vision = vision_options(args, args.tip_offset)
    _image_out(args.out)
    args.robot = "sim" if args.camera in ("sim", "rendered") else "none"
    with _opened_cell(args, vision) as (cell, camera):
        if args.tip_offset is not None:
            loaded = load_tip_offsets(args.tip_offset)
            camera.setup = camera.setup.with_tip_offsets(loaded.offsets_marker_m, loaded.sigmas_marker_m)
        sighting = camera.sight()
    image = annotate(sighting, camera.setup, camera.intrinsics)
    if not cv2.imwrite(str(args.out), image):  # checked before the sighting: a full disk, say
        raise ValueError(f"--out {args.out}: OpenCV could not write the image")
    point = {}
    for name, p in (("target", sighting.target), ("tip", sighting.tip)):
        point[name] = {
            "p_cam_m": p.p_cam_m.tolist(),
            "cov_cam_mm2": (p.cov_cam_m2 * 1e6).tolist(),
            "sigma_along_mm": p.sigma_along_axis_mm,
            "sigma_across_mm": p.sigma_across_axis_mm,
            "spread_cam_mm": (p.spread_cam_m * 1e3).tolist(),
            "markers": list(p.marker_ids),
            "frames": p.frames,
            "frames_rejected": p.frames_rejected,
        }
    markers = {
        str(i): {"reprojection_rms_px": o.reprojection_rms_px, "corner_sigma_px": o.corner_sigma_px}
        for i, o in sighting.observations.items()
    }
    for marker_id, depth_m in sighting.depth_at_markers_m.items():
        markers[str(marker_id)]["depth_sensor_m"] = depth_m
        markers[str(marker_id)]["depth_from_pose_m"] = float(
            sighting.observations[marker_id].t_cam_marker_m[2]
        )
    seen_mm = float(np.linalg.norm(sighting.seen_error_cam_m) * 1e3)
    report = {"out": str(args.out), "seen_distance_mm": seen_mm, **point, "markers": markers}
    if args.tip_offset is None and len(camera.setup.tool) > 1:
        # Each tool marker then locates its own centre: the plate's markers cannot agree on one
        # point, and the tip's covariance (widened by that misfit) says so.
        report["tip_warning"] = (
            "no --tip-offset: the tip is each tool marker's own centre, so the tool's markers disagree "
            "and the tip's sigma is meaningless; find the tip first (handeye vision tip-offset)"
        )
    print(json.dumps(report))
    return 0


def _image_out(path: Path) -> None:
    """``vision check --out``: an image file OpenCV can write, in a folder that exists, checked
    before the sighting (seconds of frames) rather than after it."""
    import cv2

    out_file("--out", path)
    if not cv2.haveImageWriter(str(path)):
        raise ValueError(f"--out {path}: OpenCV writes no image of this kind; give a .png or .jpg file")


class _opened_cell:
    """A cell for a vision command: the rendered simulated cell (the default camera, the 3-D box,
    the arm at home, a target beside the tip), or a real camera (with a UR for the tip offset)."""

    def __init__(self, args: argparse.Namespace, vision: Any):
        self._args, self._vision = args, vision
        self._cell: Any = None

    def __enter__(self) -> tuple[Any, Any]:
        from services.cell.cameras import MarkerCamera, open_camera
        from services.cell.cells import DriveCell, open_real, open_simulated
        from services.robot import workspace
        from services.spec import JobSpec
        from services.vision.intrinsics import Intrinsics
        from services.vision.setup import MarkerSetup

        args = self._args
        if args.camera == "rendered":
            camera_pose = JobSpec().camera.pose()
            lo, hi = workspace.target_box_base_m(3)
            centre = (lo + hi) / 2
            self._cell = open_simulated(
                "rendered",
                camera_pose,
                camera_pose,
                centre,
                0.0,
                [0, 3],
                workspace.home_joints_rad(3),
                self._vision,
            )
            self._cell.place("the target", centre + np.array([0.03, 0.02, -0.04]))
        elif args.camera == "sim":
            raise ValueError(
                "--camera sim sees 3-D points, not images: use --camera rendered or a real camera"
            )
        elif args.robot.startswith("ur-rtde:"):
            self._cell = open_real(args.camera, args.robot, self._vision, input)
        elif args.robot == "none":  # a camera alone: a check, or a recorded pivot
            if args.markers is None:
                raise ValueError("a real camera needs --markers")
            setup = MarkerSetup.load(args.markers)
            intrinsics = Intrinsics.load(args.intrinsics) if args.intrinsics else None
            camera = open_camera(args.camera, setup, intrinsics, self._vision.sighting, self._vision.depth)
            self._cell = DriveCell(robot=None, camera=camera, place=lambda *_: None, close=camera.close)
        else:
            raise ValueError(f"--camera {args.camera} needs a real robot for the pivot: --robot ur-rtde:HOST")
        camera = self._cell.camera
        if not isinstance(camera, MarkerCamera):
            raise ValueError(f"--camera {args.camera} does not see markers")
        return self._cell, camera

    def __exit__(self, *exc_info: object) -> None:
        if self._cell is not None:
            self._cell.close()
