"""Camera intrinsics from images of a ChArUco board.

A ChArUco board is a chessboard with an ArUco marker in each white square: the markers name the
chessboard corners, so a view that sees only part of the board still gives corners with known board
coordinates. The board frame is OpenCV's: origin at the board's outer top-left corner, x along the
``squares_x`` squares, y along the ``squares_y`` squares, z into the board, metres.

Boards follow OpenCV >= 4.6's pattern. A board with an even number of rows printed by an older
OpenCV or by a third-party generator (calib.io) shows its markers but yields no corners.
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, NamedTuple

import cv2
import numpy as np

from services.vision.intrinsics import Intrinsics
from services.vision.markers import dictionary

DistortionModel = Literal["plumb_bob", "rational_polynomial"]
ImageInput = np.ndarray | str | os.PathLike[str]

SPEC_FORMAT = (
    "squares=<X>x<Y>,square=<metres>,marker=<metres>[,dict=<DICT_...>], "
    "e.g. squares=7x5,square=0.04,marker=0.03,dict=DICT_5X5_100"
)
MIN_VIEWS = 4
# calibrateCamera's flags and how many of the coefficients it returns (up to 14) the model has
_DISTORTION = {"plumb_bob": (0, 5), "rational_polynomial": (cv2.CALIB_RATIONAL_MODEL, 8)}
# Below this a planar homography (calibrateCamera's start for each view) has no unique solution.
_MIN_CORNERS_PER_VIEW = 4


@dataclass(frozen=True)
class CharucoBoardSpec:
    """A ChArUco board: ``squares_x`` x ``squares_y`` squares of ``square_m`` metres, markers of
    ``marker_m`` metres from OpenCV's predefined ``dictionary`` (a ``cv2.aruco.DICT_*`` name)."""

    squares_x: int
    squares_y: int
    square_m: float
    marker_m: float
    dictionary: str = "DICT_5X5_100"

    def __post_init__(self) -> None:
        for name in ("squares_x", "squares_y"):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value or value < 2:
                raise ValueError(f"{name} must be a whole number of squares, at least 2, got {value!r}")
            object.__setattr__(self, name, int(value))
        if not np.isfinite(self.square_m) or self.square_m <= 0:
            raise ValueError(f"square_m must be a positive length in metres, got {self.square_m!r}")
        if not np.isfinite(self.marker_m) or not 0 < self.marker_m < self.square_m:
            raise ValueError(
                f"marker_m must be positive and smaller than square_m ({self.square_m} m), "
                f"got {self.marker_m!r}"
            )
        object.__setattr__(self, "square_m", float(self.square_m))
        object.__setattr__(self, "marker_m", float(self.marker_m))
        dictionary(self.dictionary)  # an unknown name raises, listing the known ones
        markers_needed = self.squares_x * self.squares_y // 2
        markers_held = self._dictionary().bytesList.shape[0]
        if markers_needed > markers_held:
            raise ValueError(
                f"a {self.squares_x}x{self.squares_y} board needs {markers_needed} markers; "
                f"{self.dictionary} has {markers_held}"
            )

    @classmethod
    def parse(cls, text: str) -> CharucoBoardSpec:
        """The board a command line names as ``squares=7x5,square=0.04,marker=0.03,dict=DICT_5X5_100``
        (``dict`` optional). Raises ValueError saying what is wrong and what the format is."""
        fields: dict[str, str] = {}
        for item in text.split(","):
            key, sep, value = (part.strip() for part in item.partition("="))
            if not sep or not key or not value:
                raise ValueError(
                    f"board {text!r}: {item.strip()!r} is not key=value; the format is {SPEC_FORMAT}"
                )
            if key not in ("squares", "square", "marker", "dict"):
                raise ValueError(f"board {text!r}: unknown key {key!r}; the format is {SPEC_FORMAT}")
            if key in fields:
                raise ValueError(f"board {text!r}: {key} given twice; the format is {SPEC_FORMAT}")
            fields[key] = value
        missing = [key for key in ("squares", "square", "marker") if key not in fields]
        if missing:
            raise ValueError(f"board {text!r}: missing {', '.join(missing)}; the format is {SPEC_FORMAT}")
        squares = re.fullmatch(r"(\d+)[xX](\d+)", fields["squares"])
        if squares is None:
            raise ValueError(
                f"board {text!r}: squares must be <X>x<Y> whole numbers, got {fields['squares']!r}; "
                f"the format is {SPEC_FORMAT}"
            )
        try:
            square_m, marker_m = float(fields["square"]), float(fields["marker"])
        except ValueError as exc:
            raise ValueError(
                f"board {text!r}: square and marker must be lengths in metres ({exc}); "
                f"the format is {SPEC_FORMAT}"
            ) from exc
        try:
            return cls(
                int(squares[1]), int(squares[2]), square_m, marker_m, fields.get("dict", cls.dictionary)
            )
        except ValueError as exc:
            raise ValueError(f"board {text!r}: {exc}; the format is {SPEC_FORMAT}") from exc

    def _dictionary(self) -> cv2.aruco.Dictionary:
        return dictionary(self.dictionary)

    def board(self) -> cv2.aruco.CharucoBoard:
        """The OpenCV board, lengths in metres, as the detector and ``matchImagePoints`` take it."""
        return cv2.aruco.CharucoBoard(
            (self.squares_x, self.squares_y), self.square_m, self.marker_m, self._dictionary()
        )

    def image(self, px_per_square: int, margin_px: int) -> np.ndarray:
        """The board to print or render: uint8 grey, ``squares_x * px_per_square + 2 * margin_px``
        wide, white margins. Square edges fall on pixel edges: the board point (x_m, y_m) is at the
        pixel ``margin_px - 0.5 + (x_m, y_m) * px_per_square / square_m`` (pixel centres at integers).
        """
        # a marker's bits must be at least one pixel each (its code plus a black border bit per side)
        bits = self._dictionary().markerSize + 2
        marker_px = self.marker_m / self.square_m * px_per_square
        if px_per_square < 1 or marker_px < bits:
            raise ValueError(
                f"px_per_square {px_per_square} draws {self.dictionary} markers {marker_px:.1f} px wide; "
                f"they need at least {bits} (one per bit)"
            )
        if margin_px < 0:
            raise ValueError(f"margin_px must be 0 or more, got {margin_px}")
        size = (
            self.squares_x * px_per_square + 2 * margin_px,
            self.squares_y * px_per_square + 2 * margin_px,
        )
        return self.board().generateImage(size, marginSize=margin_px)


@dataclass(frozen=True)
class RejectedView:
    """An image the fit left out: its index in the input, its name (the path, or ``image <index>``)
    and why."""

    index: int
    name: str
    reason: str


@dataclass(frozen=True)
class IntrinsicsFit:
    """The result of :func:`calibrate_intrinsics`.

    ``rms_px`` is OpenCV's reprojection RMS over every corner used; ``per_view_rms_px[i]`` and
    ``corners_used[i]`` are the RMS and the number of ChArUco corners of the input image
    ``views_used[i]``.
    """

    intrinsics: Intrinsics
    rms_px: float
    per_view_rms_px: tuple[float, ...]
    views_used: tuple[int, ...]
    views_rejected: tuple[RejectedView, ...]
    corners_used: tuple[int, ...]


class _Corners(NamedTuple):
    board_m: np.ndarray  # (N, 3) float32, the corners in the board frame
    image_px: np.ndarray  # (N, 2) float32, where the image shows them


def calibrate_intrinsics(
    images: Iterable[ImageInput],
    board: CharucoBoardSpec,
    min_corners: int = 6,
    distortion_model: DistortionModel = "plumb_bob",
) -> IntrinsicsFit:
    """Intrinsics of the camera that took ``images`` (uint8 BGR or grey arrays, or image file paths,
    all one size) of ``board``, by ``cv2.calibrateCamera``.

    Views with no board, fewer than ``min_corners`` ChArUco corners, or corners all on one line are
    left out and listed in ``views_rejected``. ``distortion_model`` is ROS's name: ``plumb_bob`` fits
    OpenCV's five coefficients (k1, k2, p1, p2, k3), ``rational_polynomial`` eight. Raises ValueError
    when fewer than four views remain, when the images differ in size, or when one cannot be read.
    """
    if isinstance(images, str | os.PathLike | np.ndarray):
        raise ValueError("images must be a sequence of images or paths, got a single one")
    if min_corners < _MIN_CORNERS_PER_VIEW:
        raise ValueError(f"min_corners must be at least {_MIN_CORNERS_PER_VIEW}, got {min_corners}")
    if distortion_model not in _DISTORTION:
        raise ValueError(
            f"distortion_model must be one of {', '.join(_DISTORTION)}, got {distortion_model!r}"
        )
    cv_board = board.board()
    detector = cv2.aruco.CharucoDetector(cv_board)
    size: tuple[int, int] | None = None
    used: list[tuple[int, _Corners]] = []
    rejected: list[RejectedView] = []
    for index, source in enumerate(images):
        name = _name(index, source)
        grey = _grey(source, name)
        image_size = (grey.shape[1], grey.shape[0])
        if size is None:
            size = image_size
        elif image_size != size:
            raise ValueError(
                f"images differ in size: the first is {size[0]}x{size[1]}, {name} is "
                f"{image_size[0]}x{image_size[1]}; calibrate one camera mode at a time"
            )
        corners = _detect(detector, cv_board, grey, min_corners)
        if isinstance(corners, str):
            rejected.append(RejectedView(index, name, corners))
        else:
            used.append((index, corners))
    if size is None or len(used) < MIN_VIEWS:
        reasons = "".join(f"; {view.name}: {view.reason}" for view in rejected)
        raise ValueError(
            f"calibration needs at least {MIN_VIEWS} views of the board, {len(used)} of "
            f"{len(used) + len(rejected)} usable{reasons}"
        )
    return _fit(used, rejected, size, distortion_model)


def _name(index: int, source: ImageInput) -> str:
    return f"image {index}" if isinstance(source, np.ndarray) else os.fspath(source)


def _grey(source: ImageInput, name: str) -> np.ndarray:
    if not isinstance(source, np.ndarray):
        if not Path(source).is_file():
            raise ValueError(f"no image file {name}")
        image = cv2.imread(os.fspath(source), cv2.IMREAD_GRAYSCALE)
        if image is None:
            raise ValueError(f"cannot read {name}: not an image file OpenCV decodes")
        return np.asarray(image)
    if source.dtype != np.uint8:
        raise ValueError(f"{name} must be uint8, got {source.dtype}")
    if source.ndim == 2:
        return source
    if source.ndim == 3 and source.shape[2] == 3:
        return cv2.cvtColor(source, cv2.COLOR_BGR2GRAY)
    raise ValueError(f"{name} must be grey (H, W) or BGR (H, W, 3), got shape {source.shape}")


def _detect(
    detector: cv2.aruco.CharucoDetector, board: cv2.aruco.CharucoBoard, grey: np.ndarray, min_corners: int
) -> _Corners | str:
    """The view's ChArUco corners (sub-pixel: the detector refines each with cornerSubPix), or why
    the view is of no use."""
    corners_px, ids, _, marker_ids = detector.detectBoard(grey)
    if marker_ids is None or len(marker_ids) == 0:
        return "no board seen"
    if corners_px is None or len(corners_px) == 0:
        return f"{len(marker_ids)} markers seen but no ChArUco corners (another board, or an old pattern?)"
    if len(corners_px) < min_corners:
        return f"too few corners: {len(corners_px)} < {min_corners}"
    if board.checkCharucoCornersCollinear(ids):
        return "the corners seen are all on one line"
    # the stubs type detectedCorners for a marker board (one quad per marker); a ChArUco board takes
    # its corners as one array
    board_m, image_px = board.matchImagePoints(corners_px, ids)  # type: ignore[call-overload]
    return _Corners(board_m.reshape(-1, 3).astype(np.float32), image_px.reshape(-1, 2).astype(np.float32))


def _fit(
    used: list[tuple[int, _Corners]],
    rejected: list[RejectedView],
    size: tuple[int, int],
    distortion_model: DistortionModel,
) -> IntrinsicsFit:
    flags, coefficients = _DISTORTION[distortion_model]
    rms, K, D, _, _, _, _, per_view = cv2.calibrateCameraExtended(
        [corners.board_m for _, corners in used],
        [corners.image_px for _, corners in used],
        size,
        np.eye(3),
        np.zeros(coefficients),
        flags=flags,
    )
    return IntrinsicsFit(
        intrinsics=Intrinsics(np.asarray(K), np.asarray(D).ravel()[:coefficients], size[0], size[1]),
        rms_px=float(rms),
        per_view_rms_px=tuple(float(e) for e in np.asarray(per_view).ravel()),
        views_used=tuple(index for index, _ in used),
        views_rejected=tuple(rejected),
        corners_used=tuple(len(corners.image_px) for _, corners in used),
    )
