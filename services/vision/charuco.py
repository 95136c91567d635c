"""Camera intrinsics from images of a calibration board: a ChArUco board (OpenCV's layout or the
legacy one) or a plain chessboard (``services/vision/chessboard.py``).

A ChArUco board is a chessboard with an ArUco marker in each white square: the markers name the
chessboard corners, so a view that sees only part of the board still gives corners with known board
coordinates. The board frame is OpenCV's: origin at the board's outer top-left corner, x along the
``squares_x`` squares, y along the ``squares_y`` squares, z into the board, metres.

Two layouts: OpenCV >= 4.6's, whose top-left square is always black, and the legacy one of older
OpenCV and of third-party generators (calib.io), whose top-left square is white when the board has
an even number of rows (with an odd number the two are one board). A board read in the wrong
layout shows its markers but yields no corners: such a view is read in the other layout too, and
the fit says which views were legacy.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from dataclasses import dataclass

import cv2
import numpy as np

from services.vision.board_fit import (
    MIN_VIEWS,
    BoardCorners,
    CornerFinder,
    DistortionModel,
    ImageInput,
    IntrinsicsFit,
    RejectedView,
    fit_views,
)
from services.vision.board_spec import grid, lengths_m, spec_error, spec_fields, spec_kind, switch
from services.vision.chessboard import CHESSBOARD_FORMAT, ChessboardSpec
from services.vision.markers import DICTIONARIES, dictionary

__all__ = [
    "MIN_VIEWS",
    "SPEC_FORMAT",
    "CharucoBoardSpec",
    "DistortionModel",
    "ImageInput",
    "IntrinsicsFit",
    "RejectedView",
    "calibrate_intrinsics",
    "parse_board",
]

SPEC_FORMAT = (
    "squares=<X>x<Y>,square=<metres>,marker=<metres>[,dict=<DICT_...>][,legacy=true], "
    "e.g. squares=7x5,square=0.04,marker=0.03,dict=DICT_5X5_100 "
    f"(a chessboard: {CHESSBOARD_FORMAT})"
)
_KEYS = ("kind", "squares", "square", "marker", "dict", "legacy")
# Below this a planar homography (calibrateCamera's start for each view) has no unique solution.
_MIN_CORNERS_PER_VIEW = 4
# Fewer markers of another dictionary than this, in a view that shows none of the board's, are
# taken for a chance match in the scene, not for the board.
_MIN_OTHER_MARKERS = 2


@dataclass(frozen=True)
class CharucoBoardSpec:
    """A ChArUco board: ``squares_x`` x ``squares_y`` squares of ``square_m`` metres, markers of
    ``marker_m`` metres from OpenCV's predefined ``dictionary`` (a ``cv2.aruco.DICT_*`` name), in
    OpenCV's layout or, ``legacy``, the one before OpenCV 4.6."""

    squares_x: int
    squares_y: int
    square_m: float
    marker_m: float
    dictionary: str = "DICT_5X5_100"
    legacy: bool = False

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
        if not isinstance(self.legacy, bool):
            raise ValueError(f"legacy must be True or False, got {self.legacy!r}")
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
        (``dict`` optional; ``legacy=true`` for the pre-4.6 layout; ``kind=charuco`` allowed). Raises
        ValueError saying what is wrong and what the format is."""
        fields = spec_fields(text, _KEYS, ("squares", "square", "marker"), SPEC_FORMAT)
        if fields.get("kind", "charuco") != "charuco":
            raise spec_error(text, f"kind must be charuco or chessboard, got {fields['kind']!r}", SPEC_FORMAT)
        squares_x, squares_y = grid(text, "squares", fields["squares"], SPEC_FORMAT)
        square_m, marker_m = lengths_m(text, fields, ("square", "marker"), SPEC_FORMAT)
        legacy = "legacy" in fields and switch(text, "legacy", fields["legacy"], SPEC_FORMAT)
        try:
            return cls(squares_x, squares_y, square_m, marker_m, fields.get("dict", cls.dictionary), legacy)
        except ValueError as exc:
            raise spec_error(text, str(exc), SPEC_FORMAT) from exc

    def _dictionary(self) -> cv2.aruco.Dictionary:
        return dictionary(self.dictionary)

    def board(self) -> cv2.aruco.CharucoBoard:
        """The OpenCV board, lengths in metres, as the detector and ``matchImagePoints`` take it."""
        board = cv2.aruco.CharucoBoard(
            (self.squares_x, self.squares_y), self.square_m, self.marker_m, self._dictionary()
        )
        board.setLegacyPattern(self.legacy)
        return board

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

    def corner_finder(self, min_corners: int = 6) -> CornerFinder:
        """The function that finds this board's ChArUco corners in a grey image (sub-pixel: the
        detector refines each with cornerSubPix), or says why the view is of no use. A view whose
        markers are seen but whose corners are not is read in the other layout too."""
        layouts = [self]
        if self.squares_y % 2 == 0:  # with an odd number of rows both layouts are one board
            layouts.append(dataclasses.replace(self, legacy=not self.legacy))
        boards = [spec.board() for spec in layouts]
        detectors = [cv2.aruco.CharucoDetector(board) for board in boards]

        def find(grey: np.ndarray) -> BoardCorners | str:
            for board, detector in zip(boards, detectors, strict=True):
                corners_px, ids, _, marker_ids = detector.detectBoard(grey)
                if marker_ids is None or len(marker_ids) == 0:
                    return "no board seen" + _other_dictionary(grey, self.dictionary)
                if corners_px is not None and len(corners_px) > 0:
                    return _corners(board, corners_px, ids, min_corners)
            either = " in either layout (OpenCV's or the legacy one)" if len(boards) > 1 else ""
            return (
                f"{len(marker_ids)} markers seen but no ChArUco corners{either}: another board? "
                "(squares=, square= and marker= as printed)"
            )

        return find


def _corners(
    board: cv2.aruco.CharucoBoard, corners_px: np.ndarray, ids: np.ndarray, min_corners: int
) -> BoardCorners | str:
    if len(corners_px) < min_corners:
        return f"too few corners: {len(corners_px)} < {min_corners}"
    if board.checkCharucoCornersCollinear(ids):
        return "the corners seen are all on one line"
    # the stubs type detectedCorners for a marker board (one quad per marker); a ChArUco board takes
    # its corners as one array
    board_m, image_px = board.matchImagePoints(corners_px, ids)  # type: ignore[call-overload]
    return BoardCorners(
        board_m.reshape(-1, 3).astype(np.float32),
        image_px.reshape(-1, 2).astype(np.float32),
        board.getLegacyPattern(),
    )


def _other_dictionary(grey: np.ndarray, own: str) -> str:
    """For a view that shows none of the board's markers: the predefined dictionary it shows the
    most markers of (of those, the smallest: a family's dictionaries nest, DICT_5X5_50's markers are
    DICT_5X5_1000's first 50), said as the ``dict=`` to give; "" when it shows none of any."""
    best: tuple[int, int, str] | None = None  # (markers seen, -the dictionary's size, its name)
    for name in DICTIONARIES:
        if name == own.upper():
            continue
        candidate = dictionary(name)
        _, ids, _ = cv2.aruco.ArucoDetector(candidate).detectMarkers(grey)
        seen = 0 if ids is None else len(ids)
        key = (seen, -candidate.bytesList.shape[0], name)
        if seen >= _MIN_OTHER_MARKERS and (best is None or key > best):
            best = key
    if best is None:
        return ""
    return f": {best[0]} markers of {best[2]} seen, none of {own}; is the board dict={best[2]}?"


def parse_board(text: str) -> CharucoBoardSpec | ChessboardSpec:
    """The board a command line names: a ChArUco board (``CharucoBoardSpec.parse``'s form, the
    default kind) or ``kind=chessboard`` (``ChessboardSpec.parse``'s)."""
    if spec_kind(text, "charuco") == "chessboard":
        return ChessboardSpec.parse(text)
    return CharucoBoardSpec.parse(text)


def calibrate_intrinsics(
    images: Iterable[ImageInput],
    board: CharucoBoardSpec | ChessboardSpec,
    min_corners: int = 6,
    distortion_model: DistortionModel = "plumb_bob",
    keep_all_views: bool = False,
) -> IntrinsicsFit:
    """Intrinsics of the camera that took ``images`` (uint8 BGR or grey arrays, or image file paths,
    all one size) of ``board``, by ``cv2.calibrateCamera``.

    Views with no board, fewer than ``min_corners`` ChArUco corners (a chessboard shows all its
    corners or none), or corners all on one line are left out and listed in ``views_rejected``, and
    so are the views the outlier rule leaves out (``services.vision.board_fit.OUTLIER_RULE``) unless
    ``keep_all_views``. ``distortion_model`` is ROS's name: ``plumb_bob`` fits OpenCV's five
    coefficients (k1, k2, p1, p2, k3), ``rational_polynomial`` eight. Raises ValueError when fewer
    than four views remain, when the images differ in size, or when one cannot be read.
    """
    if isinstance(board, ChessboardSpec):
        return fit_views(images, board.corner_finder(), distortion_model, keep_all_views)
    if min_corners < _MIN_CORNERS_PER_VIEW:
        raise ValueError(f"min_corners must be at least {_MIN_CORNERS_PER_VIEW}, got {min_corners}")
    return fit_views(images, board.corner_finder(min_corners), distortion_model, keep_all_views)
