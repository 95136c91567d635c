"""Where a real cell's images come from: :class:`~services.vision.frames.FrameSource` on a camera
OpenCV opens, on recorded image files, and on an Intel RealSense (colour, and depth aligned to it).

    source = open_source("opencv:0", Intrinsics.load("camera.yaml"))    # a UVC camera, index 0
    source = open_source("files:run1/frame_*.png", intrinsics)            # a recording, replayed
    source = open_source("realsense:123456789012", None)                  # factory intrinsics

Every ``grab`` returns a frame taken after the call began, BGR ``uint8`` (H, W, 3) or grey (H, W),
or raises :class:`~services.vision.frames.FrameError` naming the source and what went wrong. When
a source has intrinsics, every image it returns has their size: a camera that delivers another size
is refused, since a pinhole model is only valid at the resolution it was calibrated at.

The ``rendered`` camera of the simulated cell is not opened here: the cell builds it.
"""

from __future__ import annotations

import glob
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from services.vision.frames import FrameError, FrameSource
from services.vision.intrinsics import Intrinsics

# OpenCV's V4L2 backend queues 4 buffers (cap_v4l.cpp, DEFAULT_V4L_BUFFERS) that the driver fills
# while nobody reads, and one more frame may be exposing when grab() is called: discarding 5 leaves
# the next read a frame whose exposure began after the call.
DEFAULT_FLUSH_FRAMES = 5
# Auto-exposure and white balance settle over the first second of a RealSense stream (30 frames at
# 30 fps); images before that are darker or tinted, and a sighting in one is biased.
DEFAULT_WARMUP_FRAMES = 30
# librealsense's own default wait (pipeline.wait_for_frames' timeout_ms).
DEFAULT_TIMEOUT_MS = 5000
# The distortion models whose five coefficients are OpenCV's (k1, k2, p1, p2, k3), by pyrealsense2
# name. rsutil.h's rs2_project_point_to_pixel applies brown_conrady exactly as OpenCV does (radial
# factor 1 + k1 r^2 + k2 r^4 + k3 r^6, tangential p1, p2 on the undistorted point), with coeffs in
# that order (librealsense PR #7061 documents it). D400 colour streams report inverse_brown_conrady;
# its coefficients are read in the same order and as OpenCV's forward model, as realsense-ros
# publishes them (plumb_bob): librealsense found the same label to be a mislabelled forward model on
# the L515 (PR #8523) and proposed the same for the D400 (PR #13833). D415 and D435 report zeros.
_OPENCV_MODELS = ("none", "brown_conrady", "inverse_brown_conrady")

SPEC_FORMS = (
    "opencv:INDEX (a camera by index, e.g. opencv:0)",
    "opencv:URL_OR_PATH (e.g. opencv:rtsp://10.0.0.5/stream, opencv:/dev/video2, opencv:run.avi)",
    "files:GLOB (recorded images, e.g. files:run1/frame_*.png)",
    "realsense (the first RealSense found)",
    "realsense:SERIAL (a RealSense by serial number)",
)


def import_pyrealsense2(what: str) -> Any:
    """The ``pyrealsense2`` module, or an ImportError of one line saying why not: not installed
    (what to install), or installed but not loadable: its own error then, most often a shared
    library librealsense needs that the system lacks (libusb)."""
    try:
        import pyrealsense2 as rs
    except ImportError as exc:
        if isinstance(exc, ModuleNotFoundError) and exc.name == "pyrealsense2":
            raise ImportError(
                f"{what} needs Intel's pyrealsense2: pip install 'handeye-rl[realsense]'"
            ) from exc
        why = " ".join(str(exc).split())
        fix = (
            "install libusb (Debian, Ubuntu: apt install libusb-1.0-0)"
            if "libusb" in why
            else "a library it needs is missing or of another version"
        )
        raise ImportError(
            f"{what}: pyrealsense2 is installed but does not load: {why}; {fix}, then librealsense's "
            'udev rules, for the camera to open without root (docs/robot.md, "A RealSense")'
        ) from exc
    return rs


def open_source(spec: str, intrinsics: Intrinsics | None, depth: bool = False) -> FrameSource:
    """The source ``spec`` names (one of :data:`SPEC_FORMS`), with ``intrinsics`` when given.

    A RealSense given intrinsics streams at their size and uses them instead of its factory ones;
    ``depth`` opens its depth stream too (refused for a source without one).
    ``rendered`` raises ValueError too: rendered cameras are built by the simulated cell."""
    kind, _, arg = spec.partition(":")
    if kind == "rendered":
        raise ValueError(
            f"{spec!r}: rendered cameras are built by the simulated cell (services.cell.simulated), "
            "not opened from a spec"
        )
    if depth and kind != "realsense":
        raise ValueError(f"{spec!r} has no depth stream: depth needs an RGB-D camera (realsense[:SERIAL])")
    if kind == "opencv" and arg:
        return OpenCVSource(int(arg) if arg.isdigit() else arg, intrinsics)
    if kind == "files" and arg:
        return FilesSource(arg, intrinsics)
    if spec == "realsense" or (kind == "realsense" and arg):
        if intrinsics is None:
            return RealSenseSource(arg or None, depth=depth)
        return RealSenseSource(
            arg or None, intrinsics.width, intrinsics.height, depth=depth, intrinsics=intrinsics
        )
    raise ValueError(f"unknown camera {spec!r}; the forms are: {'; '.join(SPEC_FORMS)}")


class OpenCVSource:
    """A camera ``cv2.VideoCapture`` opens: a device index (``/dev/videoN``) or a URL or path.

    ``width`` and ``height`` (px) are requested from the driver, or the intrinsics' size when only
    those are given; every image is checked against the intrinsics' size. ``grab`` discards
    ``flush_frames`` frames before it reads one (see :data:`DEFAULT_FLUSH_FRAMES`): a driver queues
    frames taken before the call, and the first ones a read returns are those. It also asks for a
    one-frame queue (``CAP_PROP_BUFFERSIZE``), which V4L2 honours and other backends ignore. A
    network stream buffers more than a USB camera: raise ``flush_frames`` to cover its latency.
    On a video file every grab skips ``flush_frames`` frames. ``capture_factory`` builds the
    capture from ``device`` (default ``cv2.VideoCapture``; a test's fake).
    """

    def __init__(
        self,
        device: int | str,
        intrinsics: Intrinsics | None = None,
        width: int | None = None,
        height: int | None = None,
        flush_frames: int = DEFAULT_FLUSH_FRAMES,
        *,
        capture_factory: Callable[[int | str], Any] | None = None,
    ):
        if flush_frames < 0:
            raise ValueError(f"flush_frames must be 0 or more, got {flush_frames}")
        self.device = device
        self.flush_frames = int(flush_frames)
        self._intrinsics = intrinsics
        factory: Callable[..., Any] = cv2.VideoCapture if capture_factory is None else capture_factory
        self._capture = factory(device)
        if not self._capture.isOpened():
            self._capture.release()
            raise FrameError(
                f"camera {device!r} did not open: for an index, is the camera plugged in (/dev/videoN) "
                "and not held by another program; for a URL or path, does it exist and can this "
                "machine reach it"
            )
        if intrinsics is not None:
            width = intrinsics.width if width is None else width
            height = intrinsics.height if height is None else height
        if width is not None:
            self._capture.set(cv2.CAP_PROP_FRAME_WIDTH, width)
        if height is not None:
            self._capture.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
        self._capture.set(cv2.CAP_PROP_BUFFERSIZE, 1)
        self._closed = False

    @property
    def intrinsics(self) -> Intrinsics | None:
        return self._intrinsics

    def grab(self) -> np.ndarray:
        """A frame taken after the call began (BGR uint8, or grey), of the intrinsics' size."""
        if self._closed:
            raise FrameError(f"camera {self.device!r} is closed")
        for _ in range(self.flush_frames):
            if not self._capture.grab():
                raise FrameError(
                    f"camera {self.device!r}: grab failed (unplugged, the stream ended, or the driver "
                    "stopped delivering)"
                )
        ok, image = self._capture.read()
        if not ok or image is None:
            raise FrameError(
                f"camera {self.device!r}: read failed (unplugged, the stream ended, or the driver "
                "stopped delivering)"
            )
        return _checked(image, self._intrinsics, f"camera {self.device!r}")

    def close(self) -> None:
        """Release the device (idempotent)."""
        if not self._closed:
            self._closed = True
            self._capture.release()

    def __enter__(self) -> OpenCVSource:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


class FilesSource:
    """Recorded images: the files ``pattern`` (a glob) matches, sorted by path, one per ``grab``.

    Sorting is by name, so number frames with leading zeros. ``path`` is the file the last
    ``grab`` returned (None before the first), for a replay's report. Images keep their own
    channels (BGR, or grey), alpha dropped; anything but 8 bits per channel is refused. A file
    that cannot be read raises FrameError naming it, and the next grab moves on to the file after.
    """

    def __init__(self, pattern: str, intrinsics: Intrinsics | None = None):
        self.pattern = pattern
        self._paths = [Path(p) for p in sorted(glob.glob(pattern)) if Path(p).is_file()]
        if not self._paths:
            raise FrameError(
                f"no file matches {pattern!r}: give a glob pattern of recorded images, "
                "e.g. 'run1/frame_*.png'"
            )
        self._intrinsics = intrinsics
        self._next = 0
        self.path: Path | None = None

    @property
    def intrinsics(self) -> Intrinsics | None:
        return self._intrinsics

    def grab(self) -> np.ndarray:
        """The next image of the recording."""
        if self._next >= len(self._paths):
            raise FrameError(f"recording {self.pattern!r} exhausted after {len(self._paths)} images")
        path = self._paths[self._next]
        self._next += 1
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise FrameError(f"cannot read image {path}: not a file OpenCV can decode, or not readable")
        if image.dtype != np.uint8:
            raise FrameError(f"image {path} has {image.dtype} pixels; the vision code takes 8-bit images")
        if image.ndim == 3 and image.shape[2] == 4:
            image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
        image = _checked(image, self._intrinsics, f"image {path}")
        self.path = path
        return image

    def close(self) -> None:
        """Nothing to release: files are read one at a time."""


class RealSenseSource:
    """An Intel RealSense over pyrealsense2: the colour stream, BGR8, and with ``depth`` the depth
    stream aligned to it. It has not run on a real camera here:
    tests/services/cell/test_source_realsense.py drives it through a fake of pyrealsense2's
    pipeline, profiles and frames.

    ``serial`` picks the camera (None: the first found); ``width`` x ``height`` px at ``fps`` is
    the colour stream's mode. ``intrinsics`` are the colour stream's factory intrinsics, read from
    its stream profile (distortion models ``none``, ``brown_conrady`` and ``inverse_brown_conrady``
    map to OpenCV's k1, k2, p1, p2, k3 as they stand; any other is refused), unless ``intrinsics``
    is given: a calibration of your own, at the stream's size, replaces them.

    The first ``warmup_frames`` frames after start are discarded (see
    :data:`DEFAULT_WARMUP_FRAMES`). Each grab discards one frameset and returns the next: the
    pipeline keeps the latest unread frameset, which may predate the call. ``timeout_ms`` bounds
    each wait for frames. ``pipeline_factory`` builds the pipeline (default ``rs.pipeline``; e.g.
    ``lambda: rs.pipeline(ctx)``).
    """

    def __init__(
        self,
        serial: str | None = None,
        width: int = 1280,
        height: int = 720,
        fps: int = 30,
        depth: bool = False,
        pipeline_factory: Callable[[], Any] | None = None,
        *,
        intrinsics: Intrinsics | None = None,
        warmup_frames: int = DEFAULT_WARMUP_FRAMES,
        timeout_ms: int = DEFAULT_TIMEOUT_MS,
    ):
        rs = import_pyrealsense2("RealSenseSource")
        if intrinsics is not None and intrinsics.size != (width, height):
            raise ValueError(
                f"the intrinsics are for {intrinsics.width} x {intrinsics.height} px images, the stream "
                f"is {width} x {height} px: stream at the calibrated size"
            )
        if warmup_frames < 0 or timeout_ms < 1:
            raise ValueError(
                f"warmup_frames must be >= 0 and timeout_ms >= 1, got {warmup_frames}, {timeout_ms}"
            )
        self.name = f"RealSense {serial}" if serial else "RealSense (first found)"
        self.timeout_ms = int(timeout_ms)
        self._rs = rs
        config = rs.config()
        if serial:
            config.enable_device(serial)
        config.enable_stream(rs.stream.color, width, height, rs.format.bgr8, fps)
        if depth:
            # The depth sensor's own resolution: rs.align resamples it to the colour image.
            config.enable_stream(rs.stream.depth, rs.format.z16, fps)
        self._pipeline = (pipeline_factory or rs.pipeline)()
        try:
            profile = self._pipeline.start(config)
        except RuntimeError as exc:
            raise FrameError(
                f"{self.name} did not start {width} x {height} px at {fps} fps: {exc} (is it plugged "
                "into USB 3, is the mode one it offers, is another program streaming from it?)"
            ) from exc
        self._started = True
        try:
            if intrinsics is None:
                stream = profile.get_stream(rs.stream.color).as_video_stream_profile()
                intrinsics = self._converted(stream.get_intrinsics())
            self._intrinsics = intrinsics
            self._depth_scale_m = (
                float(profile.get_device().first_depth_sensor().get_depth_scale()) if depth else 0.0
            )
            self._align = rs.align(rs.stream.color) if depth else None
            for _ in range(warmup_frames):
                self._wait()
        except BaseException:
            self.close()
            raise

    @property
    def intrinsics(self) -> Intrinsics:
        return self._intrinsics

    def grab(self) -> np.ndarray:
        """The colour frame, BGR uint8 (H, W, 3), taken after the call began."""
        return self._colour(self._fresh())

    def grab_with_depth(self) -> tuple[np.ndarray, np.ndarray]:
        """``(image, depth_m)``: the colour frame and the depth aligned to it (H, W), metres along
        the optical axis, 0 where the sensor saw nothing."""
        if self._align is None:
            raise FrameError(f"{self.name} was opened without depth: RealSenseSource(..., depth=True)")
        frames = self._align.process(self._fresh())
        image = self._colour(frames)
        depth_frame = frames.get_depth_frame()
        if not depth_frame:
            raise FrameError(f"{self.name}: the frameset has no depth frame")
        raw = np.asanyarray(depth_frame.get_data())
        if raw.shape != image.shape[:2]:
            raise FrameError(
                f"{self.name}: depth aligned to colour is {raw.shape[1]} x {raw.shape[0]} px, the colour "
                f"image {image.shape[1]} x {image.shape[0]} px"
            )
        return image, raw.astype(float) * self._depth_scale_m

    def close(self) -> None:
        """Stop streaming (idempotent)."""
        if self._started:
            self._started = False
            self._pipeline.stop()

    def __enter__(self) -> RealSenseSource:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # -- frames -----------------------------------------------------------------------------------

    def _wait(self) -> Any:
        if not self._started:
            raise FrameError(f"{self.name} is closed")
        try:
            return self._pipeline.wait_for_frames(self.timeout_ms)
        except RuntimeError as exc:  # librealsense: "Frame didn't arrive within N"
            raise FrameError(
                f"{self.name}: no frames within {self.timeout_ms} ms ({exc}): unplugged, or the USB link "
                "cannot carry the stream"
            ) from exc

    def _fresh(self) -> Any:
        self._wait()
        return self._wait()

    def _colour(self, frames: Any) -> np.ndarray:
        colour = frames.get_color_frame()
        if not colour:
            raise FrameError(f"{self.name}: the frameset has no colour frame")
        # A copy: the frame's buffer goes back to the SDK's pool once the frame is released.
        image = np.array(colour.get_data(), dtype=np.uint8, copy=True)
        return _checked(image, self._intrinsics, self.name)

    def _converted(self, intrin: Any) -> Intrinsics:
        """pyrealsense2's ``intrinsics`` (fx, fy, ppx, ppy, model, coeffs, width, height) as
        :class:`Intrinsics`. ppx, ppy count pixels as OpenCV does (rs2_fov adds half a pixel for
        the image edge), so they are cx, cy as they stand."""
        models = {getattr(self._rs.distortion, name): name for name in _OPENCV_MODELS}
        if intrin.model not in models:
            raise FrameError(
                f"{self.name}: the colour stream's distortion model is {intrin.model.name}, which OpenCV's "
                f"k1, k2, p1, p2, k3 cannot express (accepted: {', '.join(_OPENCV_MODELS)}): calibrate "
                "the camera yourself and pass intrinsics="
            )
        coefficients = np.zeros(5) if models[intrin.model] == "none" else np.asarray(intrin.coeffs, float)
        return Intrinsics.pinhole(
            intrin.fx, intrin.fy, intrin.ppx, intrin.ppy, intrin.width, intrin.height, coefficients
        )


def _checked(image: np.ndarray, intrinsics: Intrinsics | None, what: str) -> np.ndarray:
    """``image`` if it is an 8-bit BGR or grey image of the intrinsics' size, else FrameError."""
    if image.dtype != np.uint8 or not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 3)):
        raise FrameError(f"{what} gave a {image.dtype} image of shape {image.shape}, not BGR or grey uint8")
    height, width = image.shape[:2]
    if intrinsics is not None and (width, height) != intrinsics.size:
        raise FrameError(
            f"{what} gave a {width} x {height} px image, its intrinsics are for {intrinsics.width} x "
            f"{intrinsics.height} px: stream at the calibrated size, or calibrate at this one"
        )
    return image
