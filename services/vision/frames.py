"""Where images come from: a camera device, recorded files, a renderer (:mod:`services.cell`
has them). The vision code asks a source for frames and nothing else.

An image is a ``uint8`` array, BGR (H, W, 3) as OpenCV has them, or grey (H, W).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from services.vision.intrinsics import Intrinsics


class FrameError(RuntimeError):
    """No image: the device is gone or stopped answering, or a recording has run out. The message
    says which source and why."""


@runtime_checkable
class FrameSource(Protocol):
    """A camera's image stream.

    ``grab`` returns a frame taken *after* the call began (never one buffered before it: a
    sighting must describe the arm as it is now), or raises FrameError. ``intrinsics`` is the
    source's own calibration when it has one (a RealSense's factory intrinsics, a renderer's
    exact ones), else None and the caller supplies a file.
    """

    @property
    def intrinsics(self) -> Intrinsics | None: ...

    def grab(self) -> np.ndarray: ...

    def close(self) -> None: ...


@runtime_checkable
class DepthSource(FrameSource, Protocol):
    """A source that also measures depth, aligned to its colour image (an RGB-D camera)."""

    def grab_with_depth(self) -> tuple[np.ndarray, np.ndarray]:
        """``(image, depth_m)``: the colour frame and, per pixel of it, the depth along the optical
        axis in metres (0 or NaN where the sensor saw nothing)."""
        ...
