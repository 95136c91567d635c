"""``handeye export``: a stored calibration as ROS takes it, the same text as ``GET
/calibrations/{id}?format=ros2|easy_handeye``, with the camera driver's transform read where the
camera is (a file, or a RealSense's factory extrinsics).

    handeye export --calibration ID                                   # base -> camera_color_optical_frame
    handeye export --calibration ID --realsense                       # base -> camera_link (realsense-ros)
    handeye export --calibration ID --root-to-optical driver.yaml --format easy_handeye --out cell.calib
    handeye export --record calibration.json --tracking-base-frame camera   # usb_cam, v4l2_camera
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import Any

from handeye.arguments import Command, UserError, out_file

log = logging.getLogger("handeye.export")

# What each frame flag names (their defaults: services.calibration.export.DEFAULT_FRAMES).
FRAME_HELP = {
    "robot_base_frame": "the UR controller's base frame (ur_description calls it base)",
    "robot_effector_frame": "the flange frame (easy_handeye2's file records it)",
    "tracking_base_frame": "the camera's optical frame, its images' frame_id (usb_cam, v4l2_camera: "
    "whatever frame_id they are given; with no driver frame above it, base -> it is exported)",
    "tracking_marker_frame": "what the camera tracked (easy_handeye2's file records it)",
}


def add_export_command(command: Command) -> None:
    """``handeye export``: its flags."""
    from services.calibration.export import DEFAULT_FRAMES

    e = command(
        "export",
        description="A stored calibration for ROS: static_transform_publisher's arguments (ros2) or "
        "easy_handeye2's file, as GET /calibrations/{id}?format= gives them. Without a driver "
        "transform it publishes base -> --tracking-base-frame, the camera's optical frame. A camera "
        "driver that publishes its own frames (realsense-ros: camera_link -> camera_color_frame -> "
        "camera_color_optical_frame) has given that frame a parent already, and a second one breaks "
        "the tf tree: give the driver's transform (--root-to-optical, or --realsense) and base -> "
        "its root frame is published instead.",
    )
    source = e.add_mutually_exclusive_group(required=True)
    source.add_argument(
        "--calibration", metavar="ID", help="calibration id, from the service at --api (GET /calibrations)"
    )
    source.add_argument(
        "--record", type=Path, metavar="FILE", help="a calibration saved from GET /calibrations/{id} (JSON)"
    )
    e.add_argument("--api", default="http://127.0.0.1:8000", help="--calibration: the service's base URL")
    e.add_argument("--format", choices=["ros2", "easy_handeye"], default="ros2", help="what to write")
    e.add_argument("--out", type=Path, help="the file to write (default: stdout)")
    for key, help in FRAME_HELP.items():
        e.add_argument(f"--{key.replace('_', '-')}", dest=key, default=DEFAULT_FRAMES[key], help=help)
    e.add_argument("--name", help="easy_handeye2's calibration name (default: handeye_rl_<id>)")
    driver = e.add_mutually_exclusive_group()
    driver.add_argument(
        "--root-to-optical",
        metavar="FILE|NUMBERS",
        help="the driver's transform from its root frame to --tracking-base-frame (the optical "
        "frame's pose in the root frame): a YAML or JSON file (frame_id, child_frame_id, and "
        "translation with rotation, or matrix), or x,y,z,qx,qy,qz,qw, or 16 numbers (4 x 4, row by row)",
    )
    driver.add_argument(
        "--realsense",
        nargs="?",
        const="",
        metavar="SERIAL",
        help="the driver's transform from this RealSense's factory extrinsics, as realsense-ros "
        "publishes it (camera_link -> camera_color_optical_frame; the first camera found without SERIAL)",
    )
    e.add_argument(
        "--camera-root-frame",
        help="the driver's root frame, exported as base's child (default: the file's frame_id; "
        "camera_link with --realsense)",
    )
    e.set_defaults(func=cmd_export)


def cmd_export(args: argparse.Namespace) -> int:
    from services.calibration import export
    from services.cell.client import HandEyeClient, ServiceError
    from services.vision.frames import FrameError

    frames = {key: getattr(args, key) for key in FRAME_HELP}
    named = {**frames, "camera_root_frame": args.camera_root_frame}
    for key, frame in named.items():
        problem = export.frame_name_problem(frame) if frame is not None else None
        if problem:
            raise UserError(f"--{key.replace('_', '-')}: {problem}")
    if args.name is not None and (problem := export.calibration_name_problem(args.name)):
        raise UserError(f"--name: {problem}")
    if args.out is not None:
        out_file("--out", args.out)
    try:
        driver = _driver_transform(args)  # the camera's side first: it fails without the service
        if args.record is not None:
            record = _read_record(args.record)
        else:
            with HandEyeClient(args.api) as client:
                record = client.calibration(args.calibration)
    except (FrameError, ImportError, ServiceError) as exc:
        raise UserError(str(exc)) from exc
    text = export.calibration_export(
        args.format,
        record,
        name=args.name if args.name is not None else f"handeye_rl_{record['id']}",
        driver=driver,
        **frames,
    )
    child = driver.root_frame if driver is not None else args.tracking_base_frame
    log.info("calibration %s: %s -> %s (%s)", record["id"], args.robot_base_frame, child, args.format)
    if args.out is None:
        sys.stdout.write(text)
    else:
        args.out.write_text(text)
    return 0


def _driver_transform(args: argparse.Namespace) -> Any:
    """The driver's transform the flags give, its frames named and checked, or None."""
    from services.calibration import camera_root
    from services.file_values import number

    if args.root_to_optical is None and args.realsense is None:
        if args.camera_root_frame is not None:
            raise UserError(
                "--camera-root-frame needs the driver's transform: --root-to-optical or --realsense"
            )
        return None
    root = args.camera_root_frame
    if args.realsense is not None:
        from services.cell.realsense_frames import ROOT_FRAME, colour_optical_in_camera_link

        driver = colour_optical_in_camera_link(args.realsense or None)
        root = root or ROOT_FRAME
    else:
        words = args.root_to_optical.replace(",", " ").split()
        if words and all(number(w) is not None for w in words):
            transform = camera_root.parse_numbers(args.root_to_optical, "--root-to-optical")
            driver = camera_root.DriverTransform(transform, source="given as --root-to-optical")
        else:
            driver = camera_root.load_driver_transform(Path(args.root_to_optical))
    return driver.named(root, args.tracking_base_frame)


def _read_record(path: Path) -> dict[str, Any]:
    """A calibration record saved from GET /calibrations/{id}: a JSON object with the fields the
    export reads, else UserError naming the file and what it lacks."""
    from services.calibration.export import RECORD_KEYS
    from services.file_values import number, shown

    try:
        record = json.loads(path.read_text())
    except OSError as exc:
        raise UserError(f"--record {path}: {exc.strerror or exc}") from exc
    except json.JSONDecodeError as exc:
        raise UserError(f"--record {path} is not JSON: {exc}") from exc
    missing = [key for key in RECORD_KEYS if not isinstance(record, dict) or key not in record]
    if missing:
        raise UserError(
            f"--record {path} is not a calibration from GET /calibrations/{{id}} (format=json): it has no "
            f"{', '.join(missing)}"
        )
    for key, n in (("position_m", 3), ("quaternion_wxyz", 4)):
        values = record[key]
        if not (isinstance(values, list) and len(values) == n and all(number(v) is not None for v in values)):
            raise UserError(f"--record {path}: {key} must be {n} numbers, got {shown(values)}")
    return record
