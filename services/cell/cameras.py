"""Cameras that see markers: any frame source (a device, recorded files, a RealSense, the rendered
cell) with the vision code behind it, as one :class:`~services.cell.protocol.SightingCamera`.

    camera = open_camera("opencv:0", MarkerSetup.load("markers.yaml"), Intrinsics.load("cam.yaml"))
    sighting = camera.sight()       # target and tip, camera frame, with their covariances
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from scipy.spatial.transform import Rotation

from services.cell.sources import open_source
from services.vision.frames import DepthSource, FrameSource
from services.vision.intrinsics import Intrinsics
from services.vision.plate_track import PlateTrack
from services.vision.setup import MarkerSetup
from services.vision.sighting import DEFAULT_SIGHTING, Sighting, SightingSettings, sight

# Sightings whose tool orientations differ by less than this share the plate's rotation: at a 15 cm
# lever the difference moves the tip 0.13 mm (a settled UR holds its orientation to ~0.01 degree).
TOOL_ORIENTATION_TOLERANCE_RAD = np.radians(0.05)
MAX_TOOL_ORIENTATIONS = 8


class MarkerCamera:
    """The target and the needle tip from ``setup``'s markers in ``source``'s frames.

    ``intrinsics`` default to the source's own (a RealSense's factory calibration, the renderer's);
    a source without them needs a file. ``use_depth``: an RGB-D source's depth at each marker's
    centre is read with the last frame, into ``depth_at_markers_m``; a marker's depth from its
    pose is the more precise (at 1.7 m a RealSense's depth error is ~2 %, 30 mm, against under a
    millimetre), so it is reported beside it, not fused. ``last`` is the latest sighting."""

    def __init__(
        self,
        source: FrameSource,
        setup: MarkerSetup,
        intrinsics: Intrinsics | None = None,
        settings: SightingSettings = DEFAULT_SIGHTING,
        use_depth: bool = False,
    ):
        if use_depth and not isinstance(source, DepthSource):
            raise ValueError(
                "this camera has no depth stream (use_depth needs an RGB-D source, e.g. a RealSense)"
            )
        intrinsics = intrinsics or source.intrinsics
        if intrinsics is None:
            raise ValueError(
                "this camera does not know its intrinsics: give a file (--intrinsics, OpenCV or ROS "
                "camera_info YAML; `handeye vision intrinsics` makes one from ChArUco images)"
            )
        self.source = source
        self.setup = setup
        self.intrinsics = intrinsics
        self.settings = settings
        self.use_depth = use_depth
        self.last: Sighting | None = None
        self.tool_tracks: list[tuple[np.ndarray, PlateTrack]] = []
        self._target_track: PlateTrack | None = None

    def sight(self, tool_rotation_base: np.ndarray | None = None, target_still: bool = False) -> Sighting:
        """Both points from ``settings.frames`` frames. What the cell knows makes them better
        (services/vision/plate_track.py): ``tool_rotation_base``, the tool's orientation in the
        base frame at this pose (from the arm's joints), joins the sightings at that orientation,
        which share the tool plate's rotation; ``target_still`` says the target has not moved
        since this camera's previous sighting, whose views of it this one then adds to."""
        tracks = {"tip": self._tool_track(tool_rotation_base)} if tool_rotation_base is not None else {}
        if not target_still or self._target_track is None:
            self._target_track = PlateTrack("pose")
        tracks["target"] = self._target_track
        if not self.use_depth:
            frames = [self.source.grab() for _ in range(self.settings.frames)]
            self.last = sight(frames, self.setup, self.intrinsics, self.settings, tracks)
            return self.last
        assert isinstance(self.source, DepthSource)
        frames = [self.source.grab() for _ in range(self.settings.frames - 1)]
        image, depth_m = self.source.grab_with_depth()
        seen = sight([*frames, image], self.setup, self.intrinsics, self.settings, tracks)
        depths = {i: depth_at(depth_m, o.corners_px.mean(axis=0)) for i, o in seen.observations.items()}
        self.last = replace(seen, depth_at_markers_m=depths)
        return self.last

    def _tool_track(self, R_base_tool: np.ndarray) -> PlateTrack:
        """The track of the tool plate at this orientation (within TOOL_ORIENTATION_TOLERANCE_RAD
        of one seen before), the most recent first; a new one otherwise."""
        R = np.asarray(R_base_tool, float)
        for k, (R_seen, track) in enumerate(self.tool_tracks):
            if Rotation.from_matrix(R @ R_seen.T).magnitude() <= TOOL_ORIENTATION_TOLERANCE_RAD:
                self.tool_tracks.insert(0, self.tool_tracks.pop(k))
                return track
        track = PlateTrack("rotation")
        self.tool_tracks = [(R, track), *self.tool_tracks][:MAX_TOOL_ORIENTATIONS]
        return track

    def see(self) -> tuple[np.ndarray, np.ndarray]:
        sighting = self.sight()
        return sighting.target.p_cam_m, sighting.tip.p_cam_m

    def close(self) -> None:
        self.source.close()

    def __enter__(self) -> MarkerCamera:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


def depth_at(depth_m: np.ndarray, uv_px: np.ndarray, half_px: int = 2) -> float:
    """The median of the valid depth readings (finite, > 0) within +-``half_px`` of ``uv_px``; NaN
    if there are none."""
    u, v = (int(round(c)) for c in uv_px)
    window = depth_m[max(v - half_px, 0) : v + half_px + 1, max(u - half_px, 0) : u + half_px + 1]
    valid = window[np.isfinite(window) & (window > 0)]
    return float(np.median(valid)) if valid.size else float("nan")


def open_camera(
    spec: str,
    setup: MarkerSetup,
    intrinsics: Intrinsics | None = None,
    settings: SightingSettings = DEFAULT_SIGHTING,
    use_depth: bool = False,
) -> MarkerCamera:
    """A marker camera on ``opencv:DEV``, ``files:GLOB`` or ``realsense[:SERIAL]``
    (:func:`services.cell.sources.open_source`; ``use_depth`` opens a RealSense's depth stream too);
    the rendered camera comes with its cell (``MarkerCamera(RenderedSource(cell), ...)``)."""
    source = open_source(spec, intrinsics, depth=use_depth)
    try:
        return MarkerCamera(source, setup, intrinsics, settings, use_depth)
    except BaseException:
        source.close()
        raise
