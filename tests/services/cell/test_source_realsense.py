"""The RealSense source against a fake pyrealsense2 of the library's own interface (no camera
here: this has not run on a real RealSense), and open_source's specs of every source."""

from __future__ import annotations

import sys
import types
from enum import Enum
from typing import Any

import cv2
import numpy as np
import pytest

from services.cell.sources import FilesSource, OpenCVSource, RealSenseSource, open_source
from services.vision.frames import DepthSource, FrameError, FrameSource
from tests.camera_fakes import H_PX, INTRINSICS, W_PX, FakeCapture, grey_level, write_png
from tests.services.cell.test_realsense_frames import break_pyrealsense2

# -- RealSenseSource against a fake pyrealsense2 --------------------------------------------------


class Stream(Enum):
    """pyrealsense2's ``stream`` (rs2_stream), the members used here."""

    depth = 1
    color = 2


class Format(Enum):
    """pyrealsense2's ``format`` (rs2_format), the members used here."""

    z16 = 1
    bgr8 = 6


class Distortion(Enum):
    """pyrealsense2's ``distortion`` (rs2_distortion, include/librealsense2/h/rs_types.h), all of it."""

    none = 0
    modified_brown_conrady = 1
    inverse_brown_conrady = 2
    ftheta = 3
    brown_conrady = 4
    kannala_brandt4 = 5


def fake_pyrealsense2(
    model: str = "brown_conrady",
    coeffs: tuple[float, ...] = (0.1, -0.2, 0.001, -0.002, 0.05),
    depth_size: tuple[int, int] = (W_PX // 2, H_PX // 2),
    fail_after: int | None = None,
) -> types.ModuleType:
    """A stand-in for the ``pyrealsense2`` module with the names librealsense's Python wrapper binds
    (IntelRealSense/librealsense ``wrappers/python``: ``pyrs_pipeline.cpp`` for ``pipeline``,
    ``config.enable_stream``/``enable_device``, ``pipeline_profile.get_stream``/``get_device``,
    ``wait_for_frames(timeout_ms=5000)``; ``pyrs_frame.cpp`` for ``get_color_frame``,
    ``get_depth_frame``, ``get_data``; ``c_files.cpp`` for ``intrinsics`` (width, height, ppx,
    ppy, fx, fy, model, coeffs) and the ``stream``/``format``/``distortion`` enums;
    ``pyrs_processing.cpp`` for ``align(align_to).process(frames)``; and
    ``first_depth_sensor().get_depth_scale()`` as in ``examples/align-depth2color.py``).

    The colour frame of the n-th frameset (n from 1) is a grey of level n; its depth frame reads
    1000 raw units (with a zero corner), at ``depth_size`` until aligned to the colour size. After
    ``fail_after`` framesets, wait_for_frames raises as librealsense does on a timeout. Every call is
    in the module's ``log``."""
    rs = types.ModuleType("pyrealsense2")
    log: list[tuple[str, tuple[Any, ...]]] = []

    class intrinsics:
        def __init__(self) -> None:
            self.width, self.height = W_PX, H_PX
            self.ppx, self.ppy, self.fx, self.fy = 31.25, 24.5, 61.0, 60.5
            self.model = Distortion[model]
            self.coeffs = list(coeffs)

    class video_frame:
        def __init__(self, data: np.ndarray | None) -> None:
            self._data = data

        def __bool__(self) -> bool:
            return self._data is not None

        def get_data(self) -> np.ndarray:
            assert self._data is not None
            return self._data

    class composite_frame:
        def __init__(self, number: int, depth: np.ndarray) -> None:
            self.number, self.depth = number, depth

        def get_color_frame(self) -> video_frame:
            return video_frame(np.full((H_PX, W_PX, 3), self.number, np.uint8))

        def get_depth_frame(self) -> video_frame:
            return video_frame(self.depth)

    class video_stream_profile:
        def as_video_stream_profile(self) -> video_stream_profile:
            return self

        def get_intrinsics(self) -> intrinsics:
            log.append(("get_intrinsics", ()))
            return intrinsics()

    class depth_sensor:
        def get_depth_scale(self) -> float:
            log.append(("get_depth_scale", ()))
            return 0.001

    class device:
        def first_depth_sensor(self) -> depth_sensor:
            return depth_sensor()

    class pipeline_profile:
        def get_stream(self, stream_type: Any, stream_index: int = -1) -> video_stream_profile:
            log.append(("get_stream", (stream_type,)))
            return video_stream_profile()

        def get_device(self) -> device:
            return device()

    class config:
        def enable_device(self, serial: str) -> None:
            log.append(("enable_device", (serial,)))

        def enable_stream(self, *args: Any) -> None:
            log.append(("enable_stream", args))

    class pipeline:
        def __init__(self) -> None:
            log.append(("pipeline", ()))
            self.delivered = 0

        def start(self, config: config) -> pipeline_profile:
            log.append(("start", ()))
            return pipeline_profile()

        def wait_for_frames(self, timeout_ms: int = 5000) -> composite_frame:
            log.append(("wait_for_frames", (timeout_ms,)))
            if fail_after is not None and self.delivered >= fail_after:
                raise RuntimeError(f"Frame didn't arrive within {timeout_ms}")
            self.delivered += 1
            depth = np.full((depth_size[1], depth_size[0]), 1000, np.uint16)
            depth[0, 0] = 0  # no return there
            return composite_frame(self.delivered, depth)

        def stop(self) -> None:
            log.append(("stop", ()))

    class align:
        def __init__(self, align_to: Any) -> None:
            log.append(("align", (align_to,)))

        def process(self, frames: composite_frame) -> composite_frame:
            log.append(("process", (frames.number,)))
            resampled = cv2.resize(frames.depth, (W_PX, H_PX), interpolation=cv2.INTER_NEAREST)
            return composite_frame(frames.number, resampled)

    names = {"log": log, "stream": Stream, "format": Format, "distortion": Distortion}
    for name, value in {
        **names,
        "intrinsics": intrinsics,
        "pipeline": pipeline,
        "config": config,
        "align": align,
    }.items():
        setattr(rs, name, value)
    return rs


def use(monkeypatch, rs: types.ModuleType) -> list[tuple[str, tuple[Any, ...]]]:
    monkeypatch.setitem(sys.modules, "pyrealsense2", rs)
    return rs.log


def test_factory_intrinsics_are_converted_and_grab_returns_a_fresh_bgr_frame(monkeypatch):
    rs = fake_pyrealsense2()
    log = use(monkeypatch, rs)
    source = RealSenseSource("123456789012", W_PX, H_PX, 15, warmup_frames=3)
    assert isinstance(source, FrameSource)
    assert log[:5] == [
        ("enable_device", ("123456789012",)),
        ("enable_stream", (rs.stream.color, W_PX, H_PX, rs.format.bgr8, 15)),
        ("pipeline", ()),
        ("start", ()),
        ("get_stream", (rs.stream.color,)),
    ]
    K = source.intrinsics.camera_matrix
    np.testing.assert_allclose(K, [[61.0, 0.0, 31.25], [0.0, 60.5, 24.5], [0.0, 0.0, 1.0]])
    # brown_conrady's coeffs are OpenCV's k1, k2, p1, p2, k3 in that order
    np.testing.assert_allclose(source.intrinsics.distortion, [0.1, -0.2, 0.001, -0.002, 0.05], rtol=1e-6)
    assert source.intrinsics.size == (W_PX, H_PX)
    assert [name for name, _ in log].count("wait_for_frames") == 3  # the warm-up frames, discarded
    image = source.grab()
    assert image.shape == (H_PX, W_PX, 3) and image.dtype == np.uint8
    assert grey_level(image) == 5  # frameset 4 (perhaps buffered before the call) discarded, 5 returned
    image[:] = 0  # a copy: the SDK's buffer is not the caller's
    source.close()
    source.close()
    assert [name for name, _ in log].count("stop") == 1
    with pytest.raises(FrameError, match=r"RealSense 123456789012 is closed"):
        source.grab()


@pytest.mark.parametrize(
    ("model", "expected"), [("inverse_brown_conrady", [0.1, -0.2, 0.001, -0.002, 0.05]), ("none", [0.0] * 5)]
)
def test_the_other_accepted_models(monkeypatch, model, expected):
    use(monkeypatch, fake_pyrealsense2(model=model))
    source = RealSenseSource(width=W_PX, height=H_PX, warmup_frames=0)
    np.testing.assert_allclose(source.intrinsics.distortion, expected, rtol=1e-6)
    assert source.name == "RealSense (first found)"


@pytest.mark.parametrize("model", ["ftheta", "kannala_brandt4", "modified_brown_conrady"])
def test_a_model_opencv_cannot_express_is_refused_and_the_stream_stopped(monkeypatch, model):
    log = use(monkeypatch, fake_pyrealsense2(model=model))
    with pytest.raises(
        FrameError, match=rf"distortion model is {model}, which OpenCV's .* \(accepted: none,"
    ):
        RealSenseSource(width=W_PX, height=H_PX)
    assert log[-1] == ("stop", ())


def test_own_intrinsics_replace_the_factory_ones_and_must_have_the_streams_size(monkeypatch):
    log = use(monkeypatch, fake_pyrealsense2(model="ftheta"))
    source = RealSenseSource(width=W_PX, height=H_PX, intrinsics=INTRINSICS, warmup_frames=0)
    assert source.intrinsics is INTRINSICS and ("get_intrinsics", ()) not in log
    with pytest.raises(
        ValueError, match=r"intrinsics are for 64 x 48 px images, the stream is 1280 x 720 px"
    ):
        RealSenseSource(intrinsics=INTRINSICS)


def test_depth_is_aligned_to_colour_and_in_metres(monkeypatch):
    rs = fake_pyrealsense2()
    log = use(monkeypatch, rs)
    source = RealSenseSource(width=W_PX, height=H_PX, fps=30, depth=True, warmup_frames=1)
    assert isinstance(source, DepthSource)
    assert ("enable_stream", (rs.stream.depth, rs.format.z16, 30)) in log
    assert ("align", (rs.stream.color,)) in log and ("get_depth_scale", ()) in log
    image, depth_m = source.grab_with_depth()
    assert image.shape == (H_PX, W_PX, 3) and grey_level(image) == 3
    assert log[-1] == ("process", (3,))  # the fresh frameset is the one aligned
    assert depth_m.shape == (H_PX, W_PX) and depth_m.dtype == float
    expected_m = np.ones((H_PX, W_PX))  # 1000 units x 0.001 m
    expected_m[:2, :2] = 0.0  # no return stays 0 (the depth pixel covers 2 x 2 colour pixels)
    np.testing.assert_array_equal(depth_m, expected_m)


def test_grab_with_depth_needs_depth_enabled(monkeypatch):
    use(monkeypatch, fake_pyrealsense2())
    source = RealSenseSource(width=W_PX, height=H_PX, warmup_frames=0)
    with pytest.raises(FrameError, match=r"opened without depth: RealSenseSource\(\.\.\., depth=True\)"):
        source.grab_with_depth()


def test_a_timeout_is_a_frame_error_naming_the_camera(monkeypatch):
    log = use(monkeypatch, fake_pyrealsense2(fail_after=2))
    source = RealSenseSource("987", width=W_PX, height=H_PX, warmup_frames=1, timeout_ms=250)
    with pytest.raises(
        FrameError, match=r"RealSense 987: no frames within 250 ms \(Frame didn't arrive within 250\)"
    ):
        source.grab()
    assert log[-1] == ("wait_for_frames", (250,))


def test_a_timeout_during_warm_up_stops_the_stream(monkeypatch):
    log = use(monkeypatch, fake_pyrealsense2(fail_after=0))
    with pytest.raises(FrameError, match="no frames within"):
        RealSenseSource(width=W_PX, height=H_PX)
    assert log[-1] == ("stop", ())


def test_a_pipeline_factory_builds_the_pipeline(monkeypatch):
    rs = fake_pyrealsense2()
    use(monkeypatch, rs)
    built: list[Any] = []

    def factory() -> Any:
        built.append(rs.pipeline())
        return built[-1]

    RealSenseSource(width=W_PX, height=H_PX, pipeline_factory=factory, warmup_frames=2)
    assert built[0].delivered == 2


def test_without_pyrealsense2_the_message_says_what_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)
    with pytest.raises(ImportError, match=r"pip install 'handeye-rl\[realsense\]'"):
        RealSenseSource()


def test_a_pyrealsense2_that_does_not_load_shows_its_own_error(monkeypatch):
    break_pyrealsense2(monkeypatch)  # installed, but libusb is not
    with pytest.raises(ImportError) as failed:
        RealSenseSource()
    message = str(failed.value)
    assert message.startswith("RealSenseSource: pyrealsense2 is installed but does not load: libusb-1.0.so.0")
    assert "apt install libusb-1.0-0" in message and "pip install" not in message


# -- open_source ----------------------------------------------------------------------------------


def test_specs_name_their_sources(monkeypatch, tmp_path, video):
    devices: list[int | str] = []

    def capture(device: int | str) -> FakeCapture:
        devices.append(device)
        return FakeCapture(device)

    monkeypatch.setattr(cv2, "VideoCapture", capture)
    assert isinstance(open_source("opencv:0", None), OpenCVSource)
    assert isinstance(open_source("opencv:/dev/video2", INTRINSICS), OpenCVSource)
    open_source("opencv:rtsp://10.0.0.5:554/stream", None)
    assert devices == [0, "/dev/video2", "rtsp://10.0.0.5:554/stream"]  # an index is an int

    write_png(tmp_path / "f_0.png", 1)
    files = open_source(f"files:{tmp_path}/f_*.png", INTRINSICS)
    assert isinstance(files, FilesSource) and files.intrinsics is INTRINSICS

    log = use(monkeypatch, fake_pyrealsense2())
    assert isinstance(open_source("realsense", INTRINSICS), RealSenseSource)
    assert log[0][0] == "enable_stream" and log[0][1][1:3] == (W_PX, H_PX)  # streams at the intrinsics' size
    del log[:]
    open_source("realsense:123456789012", INTRINSICS)
    assert log[0] == ("enable_device", ("123456789012",))


def test_rendered_cameras_are_the_simulated_cells():
    with pytest.raises(ValueError, match="rendered cameras are built by the simulated cell"):
        open_source("rendered", None)


@pytest.mark.parametrize("spec", ["", "webcam", "opencv", "opencv:", "files:", "realsense:", "usb:0"])
def test_a_bad_spec_lists_the_forms(spec):
    with pytest.raises(ValueError) as bad:
        open_source(spec, None)
    message = str(bad.value)
    assert f"unknown camera {spec!r}" in message
    for form in ("opencv:INDEX", "opencv:URL_OR_PATH", "files:GLOB", "realsense", "realsense:SERIAL"):
        assert form in message
