"""Planned calibration: where the arm goes next so that ``T_base_cam`` is known to a goal in the
fewest moves.

On a real arm a move costs seconds, so the samples are chosen, not collected. Each sample is a
settled pose: the tip from the joints (base frame) and as the camera saw it. The fit's
uncertainty (:func:`services.calibration.fit.covariance_pose_sigma`) is the inverse of its normal
matrix ``H = sum J_i^T W_i J_i``, which depends on where the tips are, on the camera's noise and, to
first order, on the camera's pose only through the fit itself. So once a first fit exists, the
next pose is the candidate whose sample would leave the smallest uncertainty, measured against
the goal: the one minimising ``max(rotation sigma / goal, translation sigma / goal)`` after it
(the sigmas as :func:`covariance_pose_sigma` defines them: RMS rotation angle, RMS camera-position
distance). That aims every move at whichever of the two is further from its goal. The
covariances are taken as the residuals allow (:func:`services.calibration.fit.residual_scale2`:
a vision whose covariances claim more than its sightings scatter by is believed as far as its
residuals show, at 95 % confidence), the sigmas the calibration will report.

Before the first fit (fewer than :data:`SPREAD_SAMPLES` samples) the camera is unknown, so the
first poses are spread instead: each the candidate farthest from every tip so far, the first the
box corner farthest from its centre. They stay in the box the camera sees: a model's trained box,
which its camera placements were trained to see, or a box the client allows (and vouches for).

A camera whose samples carry their own covariances and that declares no noise of its own (a
marker camera: no ``camera_noise_mm``) is sampled once a pose: a second
sighting from the same pose sees the same pixels of the same print through the same lens, so its
error is largely the first's (the floor its covariance holds does not average), and counting it
as new would shrink the sigmas the plan aims at without making the fit any better. A camera that
declares its noise (``camera_noise_mm``, the point camera's) has it fresh at every sighting, so its
plan may come back to a pose.

The candidates are a grid over the box (``GRID_PER_AXIS`` points an axis, its corners included),
the needle vertical, each with its joint solution from the arm's home pose, so that every answer
is a ``movej`` goal. Frames: base frame (UR), camera frame (OpenCV axes), metres.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from services.calibration.fit import (
    MIN_BOOTSTRAP_INLIERS,
    DegeneratePoints,
    WeightedRigidFit,
    fit_rigid_weighted,
    normal_matrix,
    pair_weights,
    pose_sigmas,
    residual_scale2,
)
from services.calibration.samples import sample_covariances_m2, tips_base_m
from services.robot import kinematics
from services.robot.arms import UR10, Arm
from services.work_limit import checkpoint

# Tips on a grid of this many points an axis of the box: corners, edges and inside. Finer grids
# pick the same corners and edges (the information of a sample grows with its lever).
GRID_PER_AXIS = 5
# Samples placed by spread before the first fit: 4 non-coplanar tips fix the camera to well under
# a degree at 0.5 mm of noise over a 30 cm box, enough to linearise the next choice about.
SPREAD_SAMPLES = 4
# The goal is met only with this many samples: fewer leave an outlier unseen (4 samples fit 6
# parameters with 6 residuals to spare) and the residuals' word on the covariances
# (residual_scale2) too loose to narrow them by much; the bootstrap sigmas need as many.
MIN_GOAL_SAMPLES = MIN_BOOTSTRAP_INLIERS
# A candidate whose tip is this close to a sample's is that sample's pose (grid points are 5 cm or
# more apart; a settled arm is within 0.1 mm of its goal).
SAME_POSE_M = 1e-3


class PlanError(ValueError):
    """No plan can be made: a box that cannot calibrate, or no reachable candidate in it."""


@dataclass(frozen=True)
class SigmaGoal:
    """The calibration is done when both sigmas (RMS rotation angle, RMS camera-position
    distance) are within these, from at least MIN_GOAL_SAMPLES samples."""

    rotation_deg: float
    translation_mm: float


@dataclass(frozen=True)
class Candidate:
    """A pose the plan may send the arm to: the tip (base frame) and its joints."""

    tip_base_m: np.ndarray
    joints_rad: np.ndarray


@dataclass(frozen=True)
class PlanStep:
    """The next pose and what is known now. ``phase``: "spread" (no fit yet) or "optimal".
    The sigmas now are None before the first fit; ``predicted_*`` are after the next sample."""

    next: Candidate
    phase: str
    goal_met: bool
    samples: int
    T_base_cam: np.ndarray | None
    rotation_sigma_deg: float | None
    translation_sigma_mm: float | None
    predicted_rotation_sigma_deg: float | None
    predicted_translation_sigma_mm: float | None


def candidates(
    box_lo_m: np.ndarray,
    box_hi_m: np.ndarray,
    home_joints_rad: np.ndarray,
    tool_offset_m: np.ndarray = kinematics.TOOL_OFFSET_M,
    per_axis: int = GRID_PER_AXIS,
    arm: Arm = UR10,
) -> list[Candidate]:
    """The reachable grid points of the box, needle vertical, joints from the home pose's branch.
    Raises PlanError for a box whose tips lie on one line (the rotation about it is not
    observable) or with fewer than SPREAD_SAMPLES reachable points."""
    lo, hi = np.asarray(box_lo_m, float), np.asarray(box_hi_m, float)
    spans = hi - lo
    if int(np.sum(spans > 1e-3)) < 2:
        raise PlanError(
            f"the box {lo.round(4).tolist()} - {hi.round(4).tolist()} (base frame, m) spans fewer than 2 "
            "axes: tips on one line leave the camera's rotation about it unobservable; allow a box of "
            "at least two axes (a 2-D or 3-D model's, or box_base_m)"
        )
    axes = [np.linspace(lo[i], hi[i], per_axis if spans[i] > 1e-3 else 1) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    found = []
    for tip in grid:
        try:
            q = kinematics.ik(tip, home_joints_rad, tool_offset_m=tool_offset_m, arm=arm)
        except kinematics.Unreachable:
            continue
        found.append(Candidate(tip, q))
    if len(found) < SPREAD_SAMPLES:
        raise PlanError(
            f"only {len(found)} of the box's {len(grid)} grid points are reachable with the needle "
            f"vertical; at least {SPREAD_SAMPLES} are needed: allow a box within the arm's reach"
        )
    return found


def plan_next(
    tip_base_m: np.ndarray,
    tip_cam_m: np.ndarray,
    cov_cam_m2: np.ndarray,
    pool: list[Candidate],
    goal: SigmaGoal,
    next_cov_cam_m2: np.ndarray | None,
    once_a_pose: bool = False,
) -> PlanStep:
    """The next pose for samples so far (``tip_base_m``, ``tip_cam_m`` (N, 3), their covariances
    ``cov_cam_m2`` (N, 3, 3), camera frame), from ``pool``, for a new sample of covariance
    ``next_cov_cam_m2`` (3, 3) (module docstring). ``once_a_pose``: leave out the poses sampled
    already (while any is left)."""
    tip_base_m = np.asarray(tip_base_m, float).reshape(-1, 3)
    tip_cam_m = np.asarray(tip_cam_m, float).reshape(-1, 3)
    cov_cam_m2 = np.asarray(cov_cam_m2, float).reshape(-1, 3, 3)
    if once_a_pose and len(tip_base_m):
        fresh = [c for c in pool if np.linalg.norm(tip_base_m - c.tip_base_m, axis=1).min() > SAME_POSE_M]
        pool = fresh or pool
    tips = np.array([c.tip_base_m for c in pool])
    fit = _fit(tip_cam_m, tip_base_m, cov_cam_m2) if len(tip_base_m) >= SPREAD_SAMPLES else None
    if fit is None:
        if len(tip_base_m) == 0:
            pick = int(np.argmax(np.linalg.norm(tips - tips.mean(axis=0), axis=1)))
        else:
            gaps = np.linalg.norm(tips[:, None, :] - tip_base_m[None, :, :], axis=2).min(axis=1)
            pick = int(np.argmax(gaps))
        return PlanStep(pool[pick], "spread", False, len(tip_base_m), None, None, None, None, None)
    assert next_cov_cam_m2 is not None, "the samples that fitted a camera say the next one's noise"
    T = fit.T_base_cam
    R, t = T[:3, :3], T[:3, 3]
    keep = fit.inliers
    # The covariances as the residuals allow (residual_scale2), the next sample's alike.
    scale2 = residual_scale2(fit.mahalanobis[keep])
    H = normal_matrix(tip_cam_m[keep] @ R.T, pair_weights(R, cov_cam_m2[keep] * scale2))
    rotation_deg, translation_mm = pose_sigmas(np.linalg.inv(H))
    # Each candidate's own term: its tip as the fitted camera would see it, with the new noise.
    q_m = tips - t
    W = pair_weights(R, np.broadcast_to(next_cov_cam_m2 * scale2, (len(pool), 3, 3)))
    scores, after = [], []
    for i in range(len(pool)):
        checkpoint()
        sigmas = pose_sigmas(np.linalg.inv(H + normal_matrix(q_m[i : i + 1], W[i : i + 1])))
        after.append(sigmas)
        scores.append(max(sigmas[0] / goal.rotation_deg, sigmas[1] / goal.translation_mm))
    pick = int(np.argmin(scores))
    return PlanStep(
        next=pool[pick],
        phase="optimal",
        goal_met=len(tip_base_m) >= MIN_GOAL_SAMPLES
        and rotation_deg <= goal.rotation_deg
        and translation_mm <= goal.translation_mm,
        samples=len(tip_base_m),
        T_base_cam=T,
        rotation_sigma_deg=rotation_deg,
        translation_sigma_mm=translation_mm,
        predicted_rotation_sigma_deg=after[pick][0],
        predicted_translation_sigma_mm=after[pick][1],
    )


def _fit(tip_cam_m: np.ndarray, tip_base_m: np.ndarray, cov_cam_m2: np.ndarray) -> WeightedRigidFit | None:
    """The weighted fit of the samples so far, or None while they cannot fix a camera."""
    try:
        return fit_rigid_weighted(tip_cam_m, tip_base_m, cov_cam_m2)
    except DegeneratePoints:
        return None


def plan_from_samples(
    tip_cam_m: np.ndarray,
    joints_rad: np.ndarray,
    tip_cov_cam_mm2: np.ndarray | None,
    camera_noise_mm: float | None,
    box_lo_m: np.ndarray,
    box_hi_m: np.ndarray,
    home_joints_rad: np.ndarray,
    tool_offset_m: np.ndarray,
    goal: SigmaGoal,
    arm: Arm = UR10,
    unseen_joints_rad: np.ndarray | None = None,
) -> tuple[PlanStep, int]:
    """:func:`plan_next` for a client's samples (``POST /calibrations/plan``): the tips in the base
    frame from the joints, each sample's covariance as sent or ``camera_noise_mm`` per axis, the
    next sample's ``camera_noise_mm`` or the samples' mean covariance; samples with covariances and
    no ``camera_noise_mm`` sampled once a pose; the poses of ``unseen_joints_rad`` (the camera did
    not see the tool there) left out. Returns the step and how many candidates it chose from.
    Raises PlanError."""
    pool = _pool(
        *(
            tuple(np.asarray(v, float).round(9).tolist())
            for v in (box_lo_m, box_hi_m, home_joints_rad, tool_offset_m)
        ),
        arm,
    )
    tip_base_m = tips_base_m(joints_rad, tool_offset_m, arm)
    if unseen_joints_rad is not None and len(unseen_joints_rad):
        unseen = tips_base_m(unseen_joints_rad, tool_offset_m, arm)
        pool = [c for c in pool if np.linalg.norm(unseen - c.tip_base_m, axis=1).min() > SAME_POSE_M] or pool
    cov_cam_m2 = sample_covariances_m2(len(tip_base_m), tip_cov_cam_mm2, camera_noise_mm)
    next_cov = (
        np.eye(3) * (camera_noise_mm * 1e-3) ** 2
        if camera_noise_mm is not None
        else cov_cam_m2.mean(axis=0)
        if len(cov_cam_m2)
        else None  # no sample yet: the spread phase weighs nothing
    )
    once_a_pose = tip_cov_cam_mm2 is not None and camera_noise_mm is None  # a marker camera's samples
    step = plan_next(tip_base_m, tip_cam_m, cov_cam_m2, pool, goal, next_cov, once_a_pose=once_a_pose)
    return step, len(pool)


@functools.lru_cache(maxsize=32)
def _pool(
    box_lo_m: tuple, box_hi_m: tuple, home_joints_rad: tuple, tool_offset_m: tuple, arm: Arm
) -> list[Candidate]:
    """The candidates of one box and arm set-up, computed once (their IK is most of a plan's time)."""
    return candidates(
        np.array(box_lo_m), np.array(box_hi_m), np.array(home_joints_rad), np.array(tool_offset_m), arm=arm
    )
