"""What an arm's kinematic error does to a calibration the fit cannot see.

A real UR is off its nominal DH by its factory calibration (millimetres on each a and d,
hundredths of a degree on each joint zero). Without its kinematics the tips the fit pairs with the
sightings come from the nominal arm, so every sample carries the same smooth, joint-dependent error:
the residuals stay small (the fit absorbs most of it into T_base_cam) and the sigmas from the
sightings' scatter say nothing of it. This module estimates it: the same samples' tips through
``DRAWS`` arms drawn within the uncertainty (uniform, as services/robot/arm_calibration.random_deltas
makes them), each refitted (Kabsch), and the RMS of the fits' departures from the nominal one is
the kinematic sigma that the reported sigmas add in quadrature. With the arm's kinematics given
there is nothing left to allow for (the sightings' sigmas alone).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.calibration.fit import kabsch, pose_errors
from services.robot import kinematics
from services.robot.arm_calibration import chain_from_deltas, random_deltas
from services.robot.arms import Arm
from services.work_limit import checkpoint

DRAWS = 64


@dataclass(frozen=True)
class ArmUncertainty:
    """How far an arm without its kinematics may be from the nominal DH: each a and d by up to
    ``length_mm``, each joint zero by up to ``zero_deg`` (uniform bounds, the factory calibration's
    size on UR arms; the HANDEYE_ARM_* settings)."""

    length_mm: float = 2.0
    zero_deg: float = 0.05


def kinematic_pose_sigma(
    arm: Arm,
    joints_rad: np.ndarray,
    tool_offset_m: np.ndarray,
    tip_cam_m: np.ndarray,
    uncertainty: ArmUncertainty,
    seed: int = 0,
) -> tuple[float, float]:
    """(rotation sigma in degrees, camera-position sigma in mm) of the fit of these samples due to
    the arm's kinematic uncertainty alone; (0, 0) when the arm is calibrated or the bounds are 0."""
    if arm.calibration is not None or (uncertainty.length_mm == 0 and uncertainty.zero_deg == 0):
        return 0.0, 0.0
    joints = np.asarray(joints_rad, float).reshape(-1, 6)
    p_cam_m = np.asarray(tip_cam_m, float).reshape(-1, 3)
    T_nominal = kabsch(p_cam_m, kinematics.fk_batch(joints, tool_offset_m, arm))
    rotations_deg, translations_mm = [], []
    for k in range(DRAWS):
        checkpoint()
        deltas = random_deltas(seed + k, uncertainty.length_mm / 1e3, math.radians(uncertainty.zero_deg))
        drawn = arm.calibrated(chain_from_deltas(arm, deltas, "drawn"))
        T_drawn = kabsch(p_cam_m, kinematics.fk_batch(joints, tool_offset_m, drawn))
        rotation_deg, translation_mm = pose_errors(T_drawn, T_nominal)
        rotations_deg.append(rotation_deg)
        translations_mm.append(translation_mm)
    return float(np.sqrt(np.mean(np.square(rotations_deg)))), float(
        np.sqrt(np.mean(np.square(translations_mm)))
    )


def allow_for_arm(
    record: dict,
    arm: Arm,
    joints_rad: np.ndarray,
    tool_offset_m: np.ndarray,
    tip_cam_m: np.ndarray,
    uncertainty: ArmUncertainty,
) -> dict:
    """``fit_samples``' record with the arm's kinematic sigma (over its inliers) added in quadrature
    to the bootstrap sigmas, and said: ``kinematic_*_sigma_*``, ``robot``. (The covariance sigmas
    are derived when a record is read, api.schemas.calibrations.CalibrationRecordOut.from_row, which adds the
    same kinematic sigmas.)"""
    inliers = np.asarray(record["inlier_mask"], bool)
    rotation_deg, translation_mm = kinematic_pose_sigma(
        arm,
        np.asarray(joints_rad, float)[inliers],
        tool_offset_m,
        np.asarray(tip_cam_m, float)[inliers],
        uncertainty,
    )
    out = dict(record)
    for key, extra in (("rotation_sigma_deg", rotation_deg), ("translation_sigma_mm", translation_mm)):
        if out[key] is not None:
            out[key] = math.hypot(out[key], extra)
    if out["rotation_sigma_deg"] is not None and (rotation_deg or translation_mm):
        out["sigma_method"] = "bootstrap+arm"
    out |= {
        "kinematic_rotation_sigma_deg": rotation_deg,
        "kinematic_translation_sigma_mm": translation_mm,
        "robot": arm.name,
    }
    return out
