"""A plain chessboard for intrinsics calibration: its spec, its image, its corners in a view.

The board is named by its inner corners (where four squares meet), as OpenCV names a chessboard:
``corners_x`` along a row, ``corners_y`` down a column, so it has ``corners_x + 1`` by
``corners_y + 1`` squares. Its corners are found by ``cv2.findChessboardCornersSB``, which OpenCV
documents as sub-pixel by itself and more accurate than ``findChessboardCorners`` with
``cornerSubPix``; a view must show the whole board. The board frame: origin at the first corner
OpenCV reports, x along its row, y down its column, z into the board, metres (a board the same
either way up is read either way round from view to view, which a calibration of intrinsics does
not mind: each view has its own pose).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from services.vision.board_fit import BoardCorners, CornerFinder
from services.vision.board_spec import grid, lengths_m, spec_error, spec_fields

CHESSBOARD_FORMAT = (
    "kind=chessboard,corners=<X>x<Y>,square=<metres>, e.g. kind=chessboard,corners=9x6,square=0.025"
)
# findChessboardCornersSB's slower search, which misses fewer boards. Its NORMALIZE_IMAGE
# (histogram equalisation) put corners 0.11 px from the truth on synthesised views against 0.09 px
# without it, and ACCURACY took twice the time for no gain there.
_FLAGS = cv2.CALIB_CB_EXHAUSTIVE
# OpenCV's chessboard detectors take at least 3 x 3 inner corners.
_MIN_CORNERS = 3


@dataclass(frozen=True)
class ChessboardSpec:
    """A chessboard of ``corners_x`` x ``corners_y`` inner corners and squares of ``square_m`` metres."""

    corners_x: int
    corners_y: int
    square_m: float

    def __post_init__(self) -> None:
        for name in ("corners_x", "corners_y"):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value or value < _MIN_CORNERS:
                raise ValueError(
                    f"{name} must be a whole number of inner corners, at least {_MIN_CORNERS}, got {value!r}"
                )
            object.__setattr__(self, name, int(value))
        if not np.isfinite(self.square_m) or self.square_m <= 0:
            raise ValueError(f"square_m must be a positive length in metres, got {self.square_m!r}")
        object.__setattr__(self, "square_m", float(self.square_m))

    @classmethod
    def parse(cls, text: str) -> ChessboardSpec:
        """The board a command line names as ``kind=chessboard,corners=9x6,square=0.025``. Raises
        ValueError saying what is wrong and what the format is."""
        fields = spec_fields(
            text, ("kind", "corners", "square"), ("kind", "corners", "square"), CHESSBOARD_FORMAT
        )
        if fields["kind"] != "chessboard":
            raise spec_error(text, f"kind must be chessboard, got {fields['kind']!r}", CHESSBOARD_FORMAT)
        corners_x, corners_y = grid(text, "corners", fields["corners"], CHESSBOARD_FORMAT)
        [square_m] = lengths_m(text, fields, ("square",), CHESSBOARD_FORMAT)
        try:
            return cls(corners_x, corners_y, square_m)
        except ValueError as exc:
            raise spec_error(text, str(exc), CHESSBOARD_FORMAT) from exc

    def corners_board_m(self) -> np.ndarray:
        """(corners_x * corners_y, 3) float32: the inner corners in the board frame, row by row, in
        the order OpenCV reports them."""
        x, y = np.meshgrid(np.arange(self.corners_x), np.arange(self.corners_y))
        grid_m = np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)]) * self.square_m
        return grid_m.astype(np.float32)

    def image(self, px_per_square: int, margin_px: int) -> np.ndarray:
        """The board to print or render: uint8 grey, ``(corners_x + 1) * px_per_square + 2 *
        margin_px`` wide, white margins, a black square top left. Square edges fall on pixel edges:
        the first inner corner is at the pixel ``margin_px - 0.5 + px_per_square`` across and down
        (pixel centres at integers)."""
        if px_per_square < 1 or margin_px < 0:
            raise ValueError(
                f"px_per_square must be 1 or more and margin_px 0 or more, got {px_per_square}, {margin_px}"
            )
        squares = np.indices((self.corners_y + 1, self.corners_x + 1)).sum(axis=0) % 2
        board = np.kron(squares, np.ones((px_per_square, px_per_square))) * 255
        return np.pad(board.astype(np.uint8), margin_px, constant_values=255)

    def corner_finder(self) -> CornerFinder:
        """The function that finds this board's corners in a grey image, or says why it cannot."""
        pattern = (self.corners_x, self.corners_y)
        board_m = self.corners_board_m()

        def find(grey: np.ndarray) -> BoardCorners | str:
            found, corners_px = cv2.findChessboardCornersSB(grey, pattern, flags=_FLAGS)
            if not found:
                return (
                    f"no chessboard of {self.corners_x}x{self.corners_y} inner corners seen "
                    "(the whole board must be in the image)"
                )
            return BoardCorners(board_m, np.asarray(corners_px, np.float32).reshape(-1, 2))

        return find
