"""The frame sources of a real cell: recorded files, a real ``cv2.VideoCapture`` on a video written
here, and fakes of ``cv2.VideoCapture`` for the failures a file cannot show (the RealSense and the
spec strings that name every source: tests/services/cell/test_source_realsense.py)."""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
import pytest

from services.cell.sources import FilesSource, OpenCVSource
from services.vision.frames import FrameError, FrameSource
from services.vision.intrinsics import Intrinsics
from tests.camera_fakes import H_PX, INTRINSICS, W_PX, FakeCapture, grey_level, write_png

# -- FilesSource ----------------------------------------------------------------------------------


def test_files_are_returned_in_sorted_order_one_per_grab_then_the_recording_is_exhausted(tmp_path):
    for index in (2, 0, 1):  # written out of order: the order is the names'
        write_png(tmp_path / f"frame_{index:03d}.png", 10 * index)
    source = FilesSource(str(tmp_path / "frame_*.png"), INTRINSICS)
    assert isinstance(source, FrameSource) and source.intrinsics is INTRINSICS and source.path is None
    for index in range(3):
        image = source.grab()
        assert image.shape == (H_PX, W_PX, 3) and image.dtype == np.uint8
        assert grey_level(image) == 10 * index and source.path == tmp_path / f"frame_{index:03d}.png"
    with pytest.raises(FrameError, match=r"recording '.*frame_\*\.png' exhausted after 3 images"):
        source.grab()
    assert source.path == tmp_path / "frame_002.png"  # still the last image returned


def test_grey_images_stay_grey_and_alpha_is_dropped(tmp_path):
    write_png(tmp_path / "a.png", 7, channels=1)
    write_png(tmp_path / "b.png", 9, channels=4)
    source = FilesSource(str(tmp_path / "*.png"))
    assert source.grab().shape == (H_PX, W_PX)
    assert source.grab().shape == (H_PX, W_PX, 3)


def test_an_unreadable_file_is_named_and_the_next_grab_moves_on(tmp_path):
    write_png(tmp_path / "frame_0.png", 10)
    (tmp_path / "frame_1.png").write_bytes(b"not a png")
    write_png(tmp_path / "frame_2.png", 30)
    source = FilesSource(str(tmp_path / "frame_*.png"))
    source.grab()
    with pytest.raises(FrameError, match=r"cannot read image .*frame_1\.png"):
        source.grab()
    assert grey_level(source.grab()) == 30 and source.path == tmp_path / "frame_2.png"


def test_a_16_bit_image_is_refused_by_name(tmp_path):
    assert cv2.imwrite(str(tmp_path / "deep.png"), np.full((H_PX, W_PX), 1000, np.uint16))
    with pytest.raises(FrameError, match=r"deep\.png has uint16 pixels"):
        FilesSource(str(tmp_path / "*.png")).grab()


def test_a_pattern_that_matches_nothing_is_refused_at_construction(tmp_path):
    (tmp_path / "sub.png").mkdir()  # a directory is no image
    with pytest.raises(FrameError, match=r"no file matches '.*\*\.png'"):
        FilesSource(str(tmp_path / "*.png"))


def test_an_image_of_another_size_than_the_intrinsics_is_refused_with_both_sizes(tmp_path):
    write_png(tmp_path / "big.png", 5, size=(80, 60))
    source = FilesSource(str(tmp_path / "*.png"), INTRINSICS)
    with pytest.raises(
        FrameError, match=r"big\.png gave a 80 x 60 px image, its intrinsics are for 64 x 48 px"
    ):
        source.grab()
    assert source.path is None


# -- OpenCVSource on a real VideoCapture ----------------------------------------------------------


def test_a_video_file_through_a_real_capture_flushes_before_each_read(video):
    with OpenCVSource(str(video), INTRINSICS, flush_frames=2) as source:
        assert isinstance(source, FrameSource) and source.intrinsics is INTRINSICS
        levels = [grey_level(source.grab()) for _ in range(4)]
        # each grab discards 2 frames and returns the third: frames 2, 5, 8, 11 of 0..11
        assert [round(level / 20) for level in levels] == [2, 5, 8, 11]
        with pytest.raises(FrameError, match=r"camera '.*run\.avi': grab failed"):
            source.grab()


def test_without_flushing_a_video_file_is_read_frame_by_frame(video):
    source = OpenCVSource(str(video), flush_frames=0)
    assert [round(grey_level(source.grab()) / 20) for _ in range(3)] == [0, 1, 2]
    source.close()
    with pytest.raises(FrameError, match="is closed"):
        source.grab()


def test_a_real_capture_of_another_size_than_the_intrinsics_is_refused(video):
    source = OpenCVSource(str(video), Intrinsics.pinhole(60.0, 60.0, 40, 30, 80, 60))
    with pytest.raises(FrameError, match=r"gave a 64 x 48 px image, its intrinsics are for 80 x 60 px"):
        source.grab()


def test_a_file_that_does_not_exist_does_not_open(tmp_path):
    with pytest.raises(FrameError, match=r"camera '.*missing\.avi' did not open"):
        OpenCVSource(str(tmp_path / "missing.avi"))


# -- OpenCVSource against a fake capture ----------------------------------------------------------


def fake_factory(captures: list[FakeCapture], **kwargs: Any):
    def factory(device: int | str) -> FakeCapture:
        captures.append(FakeCapture(device, **kwargs))
        return captures[-1]

    return factory


def test_a_grab_flushes_the_drivers_queue_before_it_reads():
    captures: list[FakeCapture] = []
    source = OpenCVSource(2, INTRINSICS, capture_factory=fake_factory(captures))
    [capture] = captures
    assert capture.log == [
        ("VideoCapture", (2,)),
        ("isOpened", ()),
        ("set", (cv2.CAP_PROP_FRAME_WIDTH, W_PX)),  # the intrinsics' size is requested
        ("set", (cv2.CAP_PROP_FRAME_HEIGHT, H_PX)),
        ("set", (cv2.CAP_PROP_BUFFERSIZE, 1)),
    ]
    del capture.log[:]
    image = source.grab()
    assert [name for name, _ in capture.log] == ["grab"] * 5 + ["read", "grab"]
    assert grey_level(image) == 6  # the frame after the five discarded ones
    source.close()
    source.close()
    assert capture.log[-1] == ("release", ()) and [n for n, _ in capture.log].count("release") == 1


def test_explicit_width_and_height_are_requested():
    captures: list[FakeCapture] = []
    OpenCVSource("rtsp://10.0.0.5/stream", width=1280, height=720, capture_factory=fake_factory(captures))
    assert ("set", (cv2.CAP_PROP_FRAME_WIDTH, 1280)) in captures[0].log
    assert ("set", (cv2.CAP_PROP_FRAME_HEIGHT, 720)) in captures[0].log


def test_a_device_that_does_not_open_is_named_and_released():
    captures: list[FakeCapture] = []
    with pytest.raises(FrameError, match=r"camera 3 did not open: for an index, is the camera plugged in"):
        OpenCVSource(3, capture_factory=fake_factory(captures, opened=False))
    assert captures[0].log[-1] == ("release", ())


def test_a_failed_read_is_named():
    source = OpenCVSource(1, flush_frames=0, capture_factory=fake_factory([], frames=0))
    with pytest.raises(FrameError, match="camera 1: read failed"):
        source.grab()


def test_a_failed_flush_is_named():
    source = OpenCVSource("rtsp://cam/stream", capture_factory=fake_factory([], frames=3))
    with pytest.raises(FrameError, match="camera 'rtsp://cam/stream': grab failed"):
        source.grab()


def test_a_driver_that_ignores_the_requested_size_is_refused_with_both_sizes():
    source = OpenCVSource(0, INTRINSICS, capture_factory=fake_factory([], size=(640, 480)))
    with pytest.raises(
        FrameError, match=r"camera 0 gave a 640 x 480 px image, its intrinsics are for 64 x 48 px"
    ):
        source.grab()


def test_a_negative_flush_is_refused():
    with pytest.raises(ValueError, match="flush_frames must be 0 or more"):
        OpenCVSource(0, flush_frames=-1, capture_factory=fake_factory([]))
