"""``handeye drive --record``: every sighting of a session as an MCAP file for Foxglove's 3-D, Image
and Plot panels, whatever the camera and the mode.

Topics (JSON encoding, JSON-schema schemas), every message of a sighting stamped at one instant:

- ``/camera/image`` (``foxglove.CompressedImage``, JPEG, frame ``camera``): the sighting's last
  frame as the camera took it; ``/camera/annotations`` (``foxglove.ImageAnnotations``): the markers
  found in it (outlines, ids), the target and the tip where they project, the seen error and each
  point's and marker's figures; ``/camera/calibration`` (``foxglove.CameraCalibration``): the
  intrinsics; ``/camera/annotated`` (``foxglove.CompressedImage``): the frame with all that drawn on
  it (:mod:`services.vision.annotate`). A marker camera's only: the point camera has no image.
- ``/tf`` (``foxglove.FrameTransform``): ``base -> flange`` from the joints, ``flange -> tip`` (the
  needle), ``base -> camera`` (the session's calibration as it converges:
  :mod:`services.cell.running_calibration`), ``base -> camera_truth`` (a simulated cell's true
  camera), ``camera -> marker_<id>`` (each marker as seen in the last frame).
- ``/markers`` (``foxglove.SceneUpdate``): each marker seen as a flat cube in its own frame (target
  plate green, tool plate cyan; one no longer seen is deleted), the seen target and tip as spheres
  in ``camera``.
- ``/handeye/sighting`` (``handeye.Sighting``): the points and covariances, the joints, the
  session's phase and, in an episode, what ``/act`` answered (``done``, the seen distance, the next
  goals).
- ``/handeye/calibration`` (``handeye.CalibrationEstimate``): each new ``base -> camera`` estimate,
  where it came from and, on a simulated cell, its error.

Times are the wall clock's: a real cell's session is recorded as it happened.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from services.calibration.fit import pose_errors
from services.cell.running_calibration import RunningCalibration
from services.cell.sighting_messages import (
    CAMERA_TRUTH_FRAME,
    image_annotations,
    intrinsics_calibration,
    marker_scene,
    marker_transforms,
)
from services.outputs.foxglove_messages import compressed_image, frame_transform_of
from services.outputs.foxglove_schemas import (
    CAMERA_CALIBRATION_SCHEMA,
    COMPRESSED_IMAGE_SCHEMA,
    FRAME_TRANSFORM_SCHEMA,
    IMAGE_ANNOTATIONS_SCHEMA,
    SCENE_UPDATE_SCHEMA,
)
from services.outputs.recording import BASE_FRAME, CAMERA_FRAME, FLANGE_FRAME, TIP_FRAME, McapLog
from services.robot import kinematics
from services.robot.arms import UR10, Arm
from services.robot.kinematics import flange_pose
from services.task.camera import CameraPose, quaternion_from_R
from services.vision.annotate import annotate
from services.vision.intrinsics import Intrinsics
from services.vision.setup import MarkerSetup
from services.vision.sighting import PointSighting, Sighting

_NUMBERS = {"type": "array", "items": {"type": "number"}}
_OR_NULL_NUMBERS = {"type": ["array", "null"], "items": {"type": "number"}}
SIGHTING_SCHEMA: dict[str, Any] = {
    "title": "handeye.Sighting",
    "description": "One sighting of a handeye drive session (camera frame, OpenCV axes; metres, radians)",
    "type": "object",
    "properties": {
        "phase": {"type": "string"},
        "episode": {"type": ["integer", "null"]},
        "step": {"type": ["integer", "null"]},
        "joints_rad": _NUMBERS,
        "target_cam_m": _NUMBERS,
        "tip_cam_m": _NUMBERS,
        "target_cov_cam_mm2": _OR_NULL_NUMBERS,
        "tip_cov_cam_mm2": _OR_NULL_NUMBERS,
        "target_markers": {"type": "array", "items": {"type": "integer"}},
        "tip_markers": {"type": "array", "items": {"type": "integer"}},
        "done": {"type": ["boolean", "null"]},
        "seen_distance_m": {"type": ["number", "null"]},
        "joint_goals_rad": _OR_NULL_NUMBERS,
    },
}
SIGHTING_SCHEMA["required"] = list(SIGHTING_SCHEMA["properties"])
CALIBRATION_SCHEMA: dict[str, Any] = {
    "title": "handeye.CalibrationEstimate",
    "description": "base -> camera as the session knows it now (base frame; metres, degrees)",
    "type": "object",
    "properties": {
        "source": {"enum": ["nominal", "fit", "calibration"]},
        "samples": {"type": "integer", "minimum": 0},
        "calibration_id": {"type": ["string", "null"]},
        "position_m": _NUMBERS,
        "quaternion_wxyz": _NUMBERS,
        "rotation_sigma_deg": {"type": ["number", "null"]},
        "translation_sigma_mm": {"type": ["number", "null"]},
        "rotation_error_deg": {"type": ["number", "null"]},
        "translation_error_mm": {"type": ["number", "null"]},
    },
}
CALIBRATION_SCHEMA["required"] = list(CALIBRATION_SCHEMA["properties"])
IMAGE_TOPICS = {
    "/camera/image": COMPRESSED_IMAGE_SCHEMA,
    "/camera/annotations": IMAGE_ANNOTATIONS_SCHEMA,
    "/camera/calibration": CAMERA_CALIBRATION_SCHEMA,
    "/camera/annotated": COMPRESSED_IMAGE_SCHEMA,
}
TOPICS = IMAGE_TOPICS | {
    "/tf": FRAME_TRANSFORM_SCHEMA,
    "/markers": SCENE_UPDATE_SCHEMA,
    "/handeye/sighting": SIGHTING_SCHEMA,
    "/handeye/calibration": CALIBRATION_SCHEMA,
}
# The phases whose sightings are calibration samples: an episode's (drive's default, every settled
# pose a sample) and a planned calibration's (its moves, and a check's).
SAMPLE_PHASES = ("episodes", "calibration")
PHASES = (*SAMPLE_PHASES, "reach", "touch")
_JPEG_QUALITY = 90
# A noiseless point camera is weighed as this noisy (mm per axis), as the plan does.
_MIN_NOISE_MM = 1e-3


class DriveRecorder:
    """Writes ``path`` as the session goes; :meth:`close` finishes the file.

    A marker camera's sightings come with its ``setup`` and ``intrinsics``; without them (the point
    camera) a sighting is its two points. ``prior_camera``: the camera the session starts from (the
    model's nominal one) as ``base -> camera`` until its samples fit one; ``true_camera``: a
    simulated cell's, recorded beside it; ``noise_mm``: the point camera's noise per axis, which
    weighs its samples. Sightings arrive through :meth:`seen` (a camera wrapped by
    :func:`services.cell.recorded_camera.recorded`), an episode's answers through :meth:`sighting`,
    the calibrations the service stores through :meth:`stored`; :attr:`phase` (one of ``PHASES``)
    says what the session is doing."""

    def __init__(
        self,
        path: str | Path,
        setup: MarkerSetup | None,
        intrinsics: Intrinsics | None,
        metadata: dict[str, Any],
        arm: Arm = UR10,
        *,
        prior_camera: CameraPose,
        true_camera: CameraPose | None = None,
        noise_mm: float = 0.0,
    ):
        if (setup is None) != (intrinsics is None):
            raise ValueError("a marker camera's recording needs both its setup and its intrinsics")
        self.path = Path(path)
        self._arm = arm  # the flange pose from the joints: the session's arm, as the service computes it
        self._setup = setup
        self._intrinsics = intrinsics
        self._true_camera = true_camera
        self._noise_mm = max(noise_mm, _MIN_NOISE_MM)
        self._calibration = RunningCalibration(prior_camera.T_base_cam, arm)
        self._file = self.path.open("wb")
        topics = TOPICS if setup is not None else {k: v for k, v in TOPICS.items() if k not in IMAGE_TOPICS}
        self._log = McapLog(self._file, topics, metadata)
        self._pending: dict[str, Any] | None = None
        self._pending_t_ns = 0
        self.phase = "episodes"
        self.sightings = 0
        self._write_estimate(time.time_ns())

    def seen(
        self,
        joints_rad: np.ndarray,
        target_cam_m: np.ndarray,
        tip_cam_m: np.ndarray,
        sighting: Sighting | None,
    ) -> None:
        """One sighting (``sighting`` None: the point camera's two points) at ``joints_rad``."""
        if self.phase not in PHASES:
            raise ValueError(f"phase must be one of {', '.join(PHASES)}, got {self.phase!r}")
        self._flush()
        t_ns = time.time_ns()
        joints_rad = np.asarray(joints_rad, float)
        if self.phase in SAMPLE_PHASES:
            cov_m2 = np.eye(3) * (self._noise_mm * 1e-3) ** 2 if sighting is None else sighting.tip.cov_cam_m2
            if self._calibration.add(tip_cam_m, joints_rad, cov_m2):
                self._write_estimate(t_ns)
        self._write_frames(t_ns, joints_rad, sighting)
        if sighting is not None:
            self._write_image(t_ns, sighting)
        self._log.add("/markers", t_ns, marker_scene(t_ns, target_cam_m, tip_cam_m, sighting, self._setup))
        target, tip = (None, None) if sighting is None else (sighting.target, sighting.tip)
        self._pending_t_ns = t_ns
        self._pending = {
            "phase": self.phase,
            "episode": None,
            "step": None,
            "joints_rad": joints_rad.tolist(),
            "target_cam_m": np.asarray(target_cam_m, float).tolist(),
            "tip_cam_m": np.asarray(tip_cam_m, float).tolist(),
            "target_cov_cam_mm2": _cov_mm2(target),
            "tip_cov_cam_mm2": _cov_mm2(tip),
            "target_markers": [] if target is None else list(target.marker_ids),
            "tip_markers": [] if tip is None else list(tip.marker_ids),
            "done": None,
            "seen_distance_m": None,
            "joint_goals_rad": None,
        }
        self.sightings += 1

    def sighting(
        self,
        episode: int,
        step: int,
        joints_rad: np.ndarray,
        sighting: Sighting | None,
        answer: dict[str, Any] | None,
    ) -> None:
        """An episode's sighting just seen (:class:`services.cell.episode.SightingRecorder`): its
        episode, step and what ``/act`` answered (None: not acted on) go with it."""
        if self._pending is None:
            raise RuntimeError(
                "no sighting to add /act's answer to: the episode's camera must be the recorded one "
                "(services.cell.recorded_camera.recorded)"
            )
        self._pending |= {"episode": episode, "step": step}
        if answer is not None:
            self._pending |= {
                "done": bool(answer["done"]),
                "seen_distance_m": float(answer["seen_distance_m"]),
                "joint_goals_rad": [float(v) for v in answer["joint_goals_rad"]],
            }
        self._flush()

    def stored(self, T_base_cam: np.ndarray, calibration_id: str) -> None:
        """The calibration the service stored (or had) that the session goes on with."""
        self._flush()
        self._calibration.stored(T_base_cam, calibration_id)
        t_ns = time.time_ns()
        self._write_estimate(t_ns)
        self._log.add("/tf", t_ns, frame_transform_of(t_ns, BASE_FRAME, CAMERA_FRAME, T_base_cam))

    def close(self) -> None:
        if not self._file.closed:
            self._flush()
            self._log.finish()
            self._file.close()

    def _flush(self) -> None:
        if self._pending is not None:
            self._log.add("/handeye/sighting", self._pending_t_ns, self._pending)
            self._pending = None

    def _write_estimate(self, t_ns: int) -> None:
        estimate = self._calibration.estimate
        T = estimate.T_base_cam
        errors: tuple[float | None, float | None] = (None, None)
        if self._true_camera is not None:
            errors = pose_errors(T, self._true_camera.T_base_cam)
        self._log.add(
            "/handeye/calibration",
            t_ns,
            {
                "source": estimate.source,
                "samples": estimate.samples,
                "calibration_id": estimate.calibration_id,
                "position_m": T[:3, 3].tolist(),
                "quaternion_wxyz": quaternion_from_R(T[:3, :3]).tolist(),
                "rotation_sigma_deg": estimate.rotation_sigma_deg,
                "translation_sigma_mm": estimate.translation_sigma_mm,
                "rotation_error_deg": errors[0],
                "translation_error_mm": errors[1],
            },
        )

    def _write_frames(self, t_ns: int, joints_rad: np.ndarray, sighting: Sighting | None) -> None:
        """Every frame of the tree at this sighting, so that any instant of the file has it whole."""
        T_flange_tip = np.eye(4)
        T_flange_tip[:3, 3] = kinematics.TOOL_OFFSET_M
        transforms = [
            frame_transform_of(t_ns, BASE_FRAME, FLANGE_FRAME, flange_pose(joints_rad, self._arm)),
            frame_transform_of(t_ns, FLANGE_FRAME, TIP_FRAME, T_flange_tip),
            frame_transform_of(t_ns, BASE_FRAME, CAMERA_FRAME, self._calibration.estimate.T_base_cam),
        ]
        if self._true_camera is not None:
            transforms.append(
                frame_transform_of(t_ns, BASE_FRAME, CAMERA_TRUTH_FRAME, self._true_camera.T_base_cam)
            )
        if sighting is not None:
            transforms += marker_transforms(t_ns, sighting)
        for message in transforms:
            self._log.add("/tf", t_ns, message)

    def _write_image(self, t_ns: int, sighting: Sighting) -> None:
        assert self._setup is not None and self._intrinsics is not None
        for topic, image in (
            ("/camera/image", sighting.image),
            ("/camera/annotated", annotate(sighting, self._setup, self._intrinsics)),
        ):
            ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, _JPEG_QUALITY])
            if not ok:
                raise RuntimeError(f"OpenCV could not encode the frame for {topic} as JPEG")
            self._log.add(topic, t_ns, compressed_image(t_ns, CAMERA_FRAME, jpeg.tobytes(), "jpeg"))
        self._log.add(
            "/camera/calibration", t_ns, intrinsics_calibration(t_ns, CAMERA_FRAME, self._intrinsics)
        )
        self._log.add(
            "/camera/annotations", t_ns, image_annotations(t_ns, sighting, self._setup, self._intrinsics)
        )


def _cov_mm2(point: PointSighting | None) -> list[float] | None:
    """A point's covariance (camera frame, mm², row-major 3x3); None without one."""
    return None if point is None else (point.cov_cam_m2 * 1e6).ravel().tolist()
