"""The flags of ``handeye drive``: the robot-side reference client, over the HTTP API."""

from __future__ import annotations

from pathlib import Path

from handeye.arguments import Command
from handeye.commands import cmd_drive
from handeye.vision_commands import add_camera_arguments


def add_drive_command(command: Command) -> None:
    """``handeye drive``: a cell (simulated, or a camera and a UR) driven through /act."""
    dr = command(
        "drive",
        description="The robot-side reference client: per target, movej home, then see, POST "
        "/models/{id}/act, movej until done or the model's max_steps; then POST /calibrations with "
        "the sightings and a touch test through /predict?mode=transform. The cell is a simulated UR10 "
        "in its own process whose camera is the model's moved by a random turn and shift drawn from "
        "--seed, never sent to the service; its truth scores every number. The last stdout line is "
        "one JSON object; progress and per-target lines go to stderr.",
    )
    dr.add_argument("--api", default="http://127.0.0.1:8000", help="the service's base URL")
    dr.add_argument("--model", required=True, help="model id (GET /models)")
    dr.add_argument(
        "--targets",
        type=int,
        default=50,
        help="episodes, one target each, uniform in the model's box",
    )
    dr.add_argument(
        "--camera-offset-deg",
        dest="camera_offset_deg",
        type=float,
        default=0.0,
        help="hidden camera: uniform +- this turn about each camera axis",
    )
    dr.add_argument(
        "--camera-offset-m",
        dest="camera_offset_m",
        type=float,
        default=0.0,
        help="hidden camera: uniform +- this shift along each base axis",
    )
    dr.add_argument(
        "--noise-mm",
        dest="noise_mm",
        type=float,
        default=0.0,
        help="camera noise, std per axis of each seen point; also sent to /act, which allows for it in done",
    )
    dr.add_argument(
        "--seed",
        type=int,
        default=0,
        help="seeds the placement, targets, touches and camera noise",
    )
    dr.add_argument(
        "--touches",
        type=int,
        default=20,
        help="new targets of the touch test after calibrating",
    )
    dr.add_argument(
        "--samples",
        choices=["all", "final"],
        default="all",
        help="calibration pairs: every settled pose's sighting, or each episode's last",
    )
    dr.add_argument(
        "--api-key", dest="api_key", help="X-API-Key for POST /calibrations (default: $HANDEYE_API_KEY)"
    )
    dr.add_argument(
        "--dry-run",
        dest="dry_run",
        action="store_true",
        help="print each joint goal instead of moving (what to run first on a real cell); "
        "the arm stays home, so calibration and touch test are skipped",
    )
    dr.add_argument(
        "--mode",
        choices=["episodes", "calibrate", "reach"],
        default="episodes",
        help="episodes: the targets' episodes, the calibration from their sightings, the touches; "
        "calibrate: the poses POST /calibrations/plan chooses until --sigma-deg and --sigma-mm, then "
        "the touches; reach: a calibration (--calibration-id if a check finds the camera unmoved, "
        "else a planned one), then each target through it in one move, the closed loop only where "
        "that misses",
    )
    dr.add_argument(
        "--calibration-id",
        dest="calibration_id",
        help="--mode reach: a stored calibration to check (3 moves) and reach through if the camera "
        "has not moved",
    )
    dr.add_argument(
        "--sigma-deg", dest="sigma_deg", type=float, default=None,
        help="--mode calibrate: the rotation sigma to reach (RMS, degrees; default 0.06)",
    )  # fmt: skip
    dr.add_argument(
        "--sigma-mm", dest="sigma_mm", type=float, default=None,
        help="--mode calibrate: the camera-position sigma to reach (RMS, mm; default 0.6)",
    )  # fmt: skip
    dr.add_argument(
        "--max-moves", dest="max_moves", type=int, default=None,
        help="--mode calibrate: stop planning after this many moves, the goal met or not (default 60)",
    )  # fmt: skip
    dr.add_argument("--quiet", action="store_true", help="no progress bar or per-target lines")
    add_camera_arguments(dr)
    dr.add_argument(
        "--tip-offset",
        dest="tip_offset",
        type=Path,
        help="the needle tip on the tool's markers (handeye vision tip-offset); without it, a marker "
        "camera's session starts with a pivot calibration",
    )
    dr.add_argument(
        "--record",
        type=Path,
        help="write the session as MCAP for Foxglove: every sighting (the raw frame and its annotations, "
        "the camera calibration, joints, points), /tf with the calibration as it converges, the plates "
        "(docs/robot.md)",
    )
    dr.add_argument(
        "--kinematics",
        type=Path,
        help="the arm's own kinematics, sent with every request: its controller's calibration.conf "
        "or ur_calibration's kinematics YAML (handeye kinematics FILE shows what is read)",
    )
    dr.add_argument(
        "--sim-arm-error",
        dest="sim_arm_error",
        type=int,
        help="--robot sim: the simulated arm off its nominal DH by this seed's made-up factory "
        "calibration (each a and d by up to 2 mm, each joint zero by up to 0.05 deg), hidden from "
        "the service",
    )
    dr.add_argument(
        "--session",
        type=Path,
        metavar="FILE",
        help="keep the session in this new JSON file as it goes (written after every finished move: "
        "the samples, the plan's state, the episodes, targets and touches done, the calibration), "
        "so that --resume can go on with it after an interruption",
    )
    dr.add_argument(
        "--resume",
        type=Path,
        metavar="FILE",
        help="go on with the session kept in this file (by --session) after an interruption, "
        "without making its finished moves again; give the session's own arguments",
    )
    dr.set_defaults(func=cmd_drive)
