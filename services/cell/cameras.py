"""Cameras that see markers: any frame source (a device, recorded files, a RealSense, the rendered
cell) with the vision code behind it, as one :class:`~services.cell.protocol.SightingCamera`.

    camera = open_camera("opencv:0", MarkerSetup.load("markers.yaml"), Intrinsics.load("cam.yaml"))
    sighting = camera.sight()       # target and tip, camera frame, with their covariances
"""

from __future__ import annotations

import numpy as np

from services.cell.sources import open_source
from services.vision.frames import FrameSource
from services.vision.intrinsics import Intrinsics
from services.vision.setup import MarkerSetup
from services.vision.sighting import DEFAULT_SIGHTING, Sighting, SightingSettings, sight


class MarkerCamera:
    """The target and the needle tip from ``setup``'s markers in ``source``'s frames.

    ``intrinsics`` default to the source's own (a RealSense's factory calibration, the renderer's);
    a source without them needs a file. ``last`` is the latest sighting (for its image and noise)."""

    def __init__(
        self,
        source: FrameSource,
        setup: MarkerSetup,
        intrinsics: Intrinsics | None = None,
        settings: SightingSettings = DEFAULT_SIGHTING,
    ):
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
        self.last: Sighting | None = None

    def sight(self) -> Sighting:
        frames = [self.source.grab() for _ in range(self.settings.frames)]
        self.last = sight(frames, self.setup, self.intrinsics, self.settings)
        return self.last

    def see(self) -> tuple[np.ndarray, np.ndarray]:
        sighting = self.sight()
        return sighting.target.p_cam_m, sighting.tip.p_cam_m

    def close(self) -> None:
        self.source.close()

    def __enter__(self) -> MarkerCamera:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


def open_camera(
    spec: str,
    setup: MarkerSetup,
    intrinsics: Intrinsics | None = None,
    settings: SightingSettings = DEFAULT_SIGHTING,
) -> MarkerCamera:
    """A marker camera on ``opencv:DEV``, ``files:GLOB`` or ``realsense[:SERIAL]``
    (:func:`services.cell.sources.open_source`); the rendered camera comes with its cell
    (``MarkerCamera(RenderedSource(cell), ...)``)."""
    source = open_source(spec, intrinsics)
    try:
        return MarkerCamera(source, setup, intrinsics, settings)
    except BaseException:
        source.close()
        raise
