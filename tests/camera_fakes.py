"""What the frame-source tests share: a small image size, its pinhole intrinsics, a grey-level
reader, a PNG writer, and a video of known frames (tests/conftest.py's ``video`` fixture)."""

from __future__ import annotations

from pathlib import Path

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
