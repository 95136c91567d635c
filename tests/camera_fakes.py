"""What the frame-source tests share: a small image size, its pinhole intrinsics, a grey-level
reader, a PNG writer, a video of known frames (tests/conftest.py's ``video`` fixture), and a fake
``cv2.VideoCapture``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np

from services.vision.intrinsics import Intrinsics

W_PX, H_PX = 64, 48
INTRINSICS = Intrinsics.pinhole(60.0, 60.0, 31.5, 23.5, W_PX, H_PX)


def grey_level(image: np.ndarray) -> int:
    return int(round(float(image.mean())))


def write_png(path: Path, level: int, size: tuple[int, int] = (W_PX, H_PX), channels: int = 3) -> None:
    shape = (size[1], size[0], channels) if channels > 1 else (size[1], size[0])
    assert cv2.imwrite(str(path), np.full(shape, level, np.uint8))


def write_video(path: Path) -> Path:
    """12 frames of 64 x 48 px, frame i a uniform grey of 20 * i (MJPG: no codec beyond OpenCV's)."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 30.0, (W_PX, H_PX))
    assert writer.isOpened()
    for i in range(12):
        writer.write(np.full((H_PX, W_PX, 3), 20 * i, np.uint8))
    writer.release()
    return path


class FakeCapture:
    """A fake ``cv2.VideoCapture``: ``isOpened()``, ``grab() -> bool``, ``read() -> (bool, image)``,
    ``set(propId, value) -> bool``, ``release()``, as OpenCV declares them in
    opencv/opencv ``modules/videoio/include/opencv2/videoio.hpp``. Frames are ``size`` px, each a
    grey one level brighter than the last; grabs and reads fail after ``frames`` frames. Every
    call is appended to ``log``."""

    def __init__(self, device: int | str, opened: bool = True, frames: int = 100, size=(W_PX, H_PX)):
        self.log: list[tuple[str, tuple[Any, ...]]] = [("VideoCapture", (device,))]
        self.opened, self.frames_left, self.size, self.level = opened, frames, size, 0

    def isOpened(self) -> bool:
        self.log.append(("isOpened", ()))
        return self.opened

    def set(self, prop_id: int, value: float) -> bool:
        self.log.append(("set", (prop_id, value)))
        return True

    def grab(self) -> bool:
        self.log.append(("grab", ()))
        self.level += 1
        self.frames_left -= 1
        return self.frames_left >= 0

    def read(self) -> tuple[bool, np.ndarray | None]:
        self.log.append(("read", ()))
        if not self.grab():
            return False, None
        return True, np.full((self.size[1], self.size[0], 3), self.level, np.uint8)

    def release(self) -> None:
        self.log.append(("release", ()))
