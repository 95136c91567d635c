"""Views of a printed board by a camera whose lens is known exactly, synthesised without a renderer.

Each camera pixel's ray (the known camera's ``Intrinsics.normalised``, so the lens distortion is
exact) is carried onto the board plane by the homography of a known pose, and the board's image is
sampled there, 2x2 per pixel and averaged so that edges are anti-aliased as a real sensor integrates
them. A board point (x_m, y_m) is at the board image's pixel ``board_px_from_m @ (x_m, y_m, 1)``.

A shaken view is a hand-held camera's: a rolling shutter reads the rows one after the other while
the camera shakes, and each row is the average of its exposure's sub-frames, blurred. It is no
single homography of the board: its corners fit no one pose, as a real blurred view's do not.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import cache

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from services.vision.intrinsics import Intrinsics

BACKGROUND = 160  # grey: neither the board's white margin nor its black squares
WIDTH, HEIGHT = 640, 480
# the camera the board tests calibrate: a wide lens with strong barrel distortion
TRUTH = Intrinsics.pinhole(600.0, 605.0, 322.0, 236.0, WIDTH, HEIGHT, [-0.25, 0.08, 0.001, -0.0005, 0.0])
# times (N,) in s -> the board's poses then: R_cam_board (N, 3, 3), t_cam_board_m (N, 3)
Motion = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


class SyntheticCamera:
    """The camera ``truth``, imaging a board image at given poses (R_cam_board, t_cam_board_m)."""

    def __init__(self, truth: Intrinsics, supersample: int = 2):
        self.truth = truth
        offsets = (np.arange(supersample) + 0.5) / supersample - 0.5
        u = (np.arange(truth.width)[:, None] + offsets).ravel()
        v = (np.arange(truth.height)[:, None] + offsets).ravel()
        uu, vv = np.meshgrid(u, v)
        xy = truth.normalised(np.column_stack([uu.ravel(), vv.ravel()]))
        # (H*S, W*S, 3): the ray (x, y, 1) of every sub-pixel sample
        self.rays_cam = np.column_stack([xy, np.ones(len(xy))]).reshape(len(v), len(u), 3)

    def render(
        self,
        board_image: np.ndarray,
        board_px_from_m: np.ndarray,
        R_cam_board: np.ndarray,
        t_cam_board_m: np.ndarray,
    ) -> np.ndarray:
        """The grey image (float, noise-free) of the board at one pose."""
        homography = board_px_from_m @ _board_from_ray(R_cam_board, t_cam_board_m)
        return self._sample(board_image, self.rays_cam @ homography.T)

    def render_moving(
        self,
        board_image: np.ndarray,
        board_px_from_m: np.ndarray,
        motion: Motion,
        exposure_s: float,
        readout_s: float,
        sub_frames: int = 6,
    ) -> np.ndarray:
        """The grey image (float, noise-free) of a board moving as ``motion`` says: row r read
        from ``r / height * readout_s``, each row averaged over its ``exposure_s``."""
        rows = self.rays_cam.shape[0]
        image = np.zeros((self.truth.height, self.truth.width))
        for k in range(sub_frames):
            t_row_s = np.arange(rows) / rows * readout_s + k / max(sub_frames - 1, 1) * exposure_s
            R_cam_board, t_cam_board_m = motion(t_row_s)
            homographies = board_px_from_m @ _board_from_ray(R_cam_board, t_cam_board_m)
            q = np.einsum("rij,rcj->rci", homographies, self.rays_cam)
            image += self._sample(board_image, q) / sub_frames
        return image

    def _sample(self, board_image: np.ndarray, q: np.ndarray) -> np.ndarray:
        # q's last row is board_from_ray's: rays meeting the plane behind the camera (w < 0) see nothing
        in_front = q[..., 2] > 0
        map_x = np.where(in_front, q[..., 0] / q[..., 2], -1).astype(np.float32)
        map_y = np.where(in_front, q[..., 1] / q[..., 2], -1).astype(np.float32)
        fine = cv2.remap(
            board_image.astype(np.float32), map_x, map_y, cv2.INTER_LINEAR, borderValue=BACKGROUND
        )
        return cv2.resize(fine, (self.truth.width, self.truth.height), interpolation=cv2.INTER_AREA)

    def view_poses(
        self, centre_board_m: np.ndarray, n: int, seed: int, distance_m: tuple[float, float] = (0.45, 0.7)
    ) -> list[tuple[np.ndarray, np.ndarray]]:
        """Board poses tilted up to 35 degrees, ``distance_m`` away, the board's centre anywhere in
        the middle 60 % of the image."""
        rng = np.random.default_rng(seed)
        poses = []
        for _ in range(n):
            tilt_deg = [rng.uniform(-35, 35), rng.uniform(-35, 35), rng.uniform(-20, 20)]
            R_cam_board = Rotation.from_euler("xyz", tilt_deg, degrees=True).as_matrix()
            centre_px = rng.uniform(0.2, 0.8, 2) * [self.truth.width, self.truth.height]
            ray = np.append(self.truth.normalised(centre_px)[0], 1.0)
            centre_cam_m = rng.uniform(*distance_m) * ray / np.linalg.norm(ray)
            poses.append((R_cam_board, centre_cam_m - R_cam_board @ centre_board_m))
        return poses


def shaken(
    R_cam_board: np.ndarray, t_cam_board_m: np.ndarray, amplitude_rad: np.ndarray, frequency_hz: float
) -> Motion:
    """A hand-held camera shaking about its centre as it looks at a board at (R_cam_board,
    t_cam_board_m): turned by ``amplitude_rad * sin(2 pi frequency_hz t)`` (a rotation vector)."""

    def motion(t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        turn = Rotation.from_rotvec(np.outer(np.sin(2 * np.pi * frequency_hz * t_s), amplitude_rad))
        return turn.as_matrix() @ R_cam_board, turn.apply(t_cam_board_m)

    return motion


@cache
def truth_camera() -> SyntheticCamera:
    """TRUTH's camera, made once (its rays take a moment) for every test module."""
    return SyntheticCamera(TRUTH)


def board_px_from_m(px_per_square: int, square_m: float, origin_px: float) -> np.ndarray:
    """The board image's pixel of a board point (x_m, y_m, 1), its frame's origin at the pixel
    (origin_px, origin_px)."""
    scale = px_per_square / square_m
    return np.array([[scale, 0, origin_px], [0, scale, origin_px], [0, 0, 1]])


def noisy(image: np.ndarray, rng: np.random.Generator, sigma: float = 2.0) -> np.ndarray:
    """``image`` with sensor noise of ``sigma`` grey levels, as the uint8 a camera gives."""
    return np.clip(np.rint(image + rng.normal(0.0, sigma, image.shape)), 0, 255).astype(np.uint8)


def _board_from_ray(R_cam_board: np.ndarray, t_cam_board_m: np.ndarray) -> np.ndarray:
    """The board plane's points (x, y, 1) from camera rays; for one pose or a stack of them."""
    # a board point (x, y, 0) is at [r1 r2 t] (x, y, 1) in the camera: its inverse takes rays to the board
    return np.linalg.inv(np.stack([R_cam_board[..., 0], R_cam_board[..., 1], t_cam_board_m], axis=-1))
