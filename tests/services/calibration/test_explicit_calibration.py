"""Explicit calibration: the rigid fit, calibration from a policy, the classical baselines, the CLI."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from handeye.cli import main
from services.calibration.classical import MIN_ROTATION_DEG, classical_estimates, plate_mount, sample_poses
from services.calibration.fit import (
    DegeneratePoints,
    fit_rigid,
    fit_rigid_weighted,
    kabsch,
    pose_errors,
    transform,
)
from services.calibration.from_policy import calibrate
from services.learning.training import train
from services.robot.kinematics import flange_pose
from services.spec import JobSpec
from services.task.env import HandEyeEnv


def random_transform(rng: np.random.Generator) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng.integers(1 << 31)).as_matrix()
    T[:3, 3] = rng.uniform(-2.0, 2.0, 3)
    return T


class OracleController:
    """A stand-in for a trained policy that knows the true camera rotation.

    The observation starts with the camera-frame tip-to-target error divided by the metres one unit
    of action moves; rotated into the base frame, that error *is* the action that puts the goal on
    the target (clipped to [-1, 1], so far targets take a few steps). It reaches every target in a
    few steps, as a well-trained policy does, without the minutes of training one costs; the
    calibration only ever sees where the tip ended, never how the policy chose its moves.
    """

    def __init__(self, spec: JobSpec):
        env = HandEyeEnv(spec)
        self.R_base_cam = env.camera.R_base_cam
        self.axes = list(env.free_axes)

    def act(self, obs: np.ndarray) -> np.ndarray:
        e_base = np.atleast_2d(obs)[:, :3] @ self.R_base_cam.T
        return np.clip(e_base[:, self.axes], -1.0, 1.0).astype(np.float32)


def test_kabsch_recovers_a_known_transform_exactly():
    rng = np.random.default_rng(1)
    T_base_cam = random_transform(rng)
    p_cam_m = rng.uniform(-0.5, 0.5, (20, 3)) + [0.0, 0.0, 1.7]
    T = kabsch(p_cam_m, transform(T_base_cam, p_cam_m))
    assert np.allclose(T, T_base_cam, atol=1e-12)
    # Planar points (a 2-D target box) still fix the transform: the determinant fix picks the
    # rotation, not the mirror image.
    p_cam_m[:, 2] = 1.7
    assert np.allclose(kabsch(p_cam_m, transform(T_base_cam, p_cam_m)), T_base_cam, atol=1e-12)


def test_kabsch_refuses_collinear_points():
    p_m = np.outer(np.linspace(0.0, 1.0, 10), [1.0, 2.0, 3.0])
    with pytest.raises(DegeneratePoints, match="one line"):
        kabsch(p_m, p_m)


@pytest.mark.parametrize("noise_mm", [0.0, 0.5])
def test_a_1d_model_is_refused_before_any_episode(noise_mm):
    """Its tips lie on a line; on the physics sim the servos scatter them a few micrometres off it,
    enough to pass Kabsch's collinearity test and give a rotation that is pure noise."""
    spec = JobSpec.model_validate({"dimension": 1})
    with pytest.raises(DegeneratePoints, match="lie on a line.*train a 2-D or 3-D model"):
        calibrate(OracleController(spec), spec, n_targets=30, noise_mm=noise_mm, n_touches=5)


def test_fit_rejects_planted_outliers():
    rng = np.random.default_rng(2)
    T_base_cam = random_transform(rng)
    p_cam_m = rng.uniform(-0.3, 0.3, (100, 3)) + [0.0, 0.0, 1.7]
    p_base_m = transform(T_base_cam, p_cam_m + rng.normal(0.0, 0.0005, p_cam_m.shape))
    outliers = rng.choice(100, 30, replace=False)  # 30 % gross errors: 2 to 20 cm, any direction
    shifts = rng.normal(size=(30, 3))
    shifts *= rng.uniform(0.02, 0.2, (30, 1)) / np.linalg.norm(shifts, axis=1, keepdims=True)
    p_base_m[outliers] += shifts

    fit = fit_rigid(p_cam_m, p_base_m)

    assert set(np.flatnonzero(~fit.inliers)) == set(outliers)
    rotation_error_deg, translation_error_mm = pose_errors(fit.T_base_cam, T_base_cam)
    assert rotation_error_deg < 0.05 and translation_error_mm < 2.0
    # A plain least-squares fit on all pairs is far off: the rejection is doing the work.
    assert pose_errors(kabsch(p_cam_m, p_base_m), T_base_cam)[1] > 10.0


def test_policy_calibration_is_exact_without_noise():
    spec = JobSpec()
    report = calibrate(OracleController(spec), spec, n_targets=30, noise_mm=0.0, n_touches=10)
    assert report["rotation_error_deg"] < 1e-6
    assert report["translation_error_mm"] < 1e-6
    assert report["inliers"] == report["pairs_used"] == 30
    # What is left is the servos settling (within 0.05 mm of the IK goal).
    assert report["touch_median_error_mm"] < 0.05
    assert report["touches_unreachable"] == 0


def test_policy_calibration_sees_the_camera_noise():
    spec = JobSpec()
    report = calibrate(OracleController(spec), spec, n_targets=60, noise_mm=0.5, n_touches=10)
    # Residuals are the noise of one sighting: 0.5 mm per axis, sqrt(3) * 0.5 = 0.87 mm RMS.
    assert 0.6 < report["residual_rms_mm"] < 1.1
    assert report["rotation_error_deg"] < 0.1
    assert report["noise_mm"] == 0.5


def test_classical_solvers_recover_the_pose_without_noise():
    rig = HandEyeEnv(JobSpec())
    estimates = classical_estimates(rig, n_poses=12, noise_mm=0.0, seed=0)
    assert len(estimates) == 8  # five hand-eye, two robot-world-hand-eye, tip points
    for name, T_base_cam in estimates.items():
        rotation_error_deg, translation_error_mm = pose_errors(T_base_cam, rig.camera.T_base_cam)
        assert rotation_error_deg < 1e-6 and translation_error_mm < 1e-6, name


def test_classical_poses_are_distinct_in_orientation():
    rig = HandEyeEnv(JobSpec())
    poses = sample_poses(rig, plate_mount(rig), 30, np.random.default_rng(0))
    rotations = Rotation.from_matrix([flange_pose(q)[:3, :3] for q in poses])
    for i in range(len(poses)):
        angles_deg = np.degrees((rotations[i].inv() * rotations).magnitude())
        assert np.sort(angles_deg)[1] >= MIN_ROTATION_DEG - 1e-9  # [0] is the pose itself


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory) -> str:
    """A 3-D policy trained for a few seconds: poor, but tip-paired calibration needs only spread."""
    spec = JobSpec.model_validate(
        {
            "sim": "kinematic",
            "eval_episodes": 10,
            "ppo": {"rollout_steps": 1024},
            "budget": {"max_episodes": 300, "stop_at_success": None},
        }
    )
    out = tmp_path_factory.mktemp("model")
    train(spec).policy.save(out / "policy.pt")
    return str(out)


def test_cli_calibrate_prints_the_report(tiny_model, capsys):
    code = main(
        ["calibrate", "--model", tiny_model, "--targets", "40", "--touches", "5", "--noise-mm", "0.5"]
    )
    assert code == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    required = {
        "T_base_cam",
        "rotation_error_deg",
        "translation_error_mm",
        "residual_rms_mm",
        "touch_median_error_mm",
        "touch_p95_error_mm",
        "inliers",
        "pairs_used",
    }
    assert required <= report.keys()
    T = np.array(report["T_base_cam"])
    assert T.shape == (4, 4) and np.allclose(T[3], [0, 0, 0, 1])
    assert math.isfinite(report["rotation_error_deg"]) and report["pairs_used"] == 40


def test_cli_compare_calibration_writes_table_and_plot(tiny_model, tmp_path, capsys):
    out = tmp_path / "compare"
    argv = [
        "compare-calibration",
        "--model",
        tiny_model,
        "--out",
        str(out),
        "--noise-mm",
        "0",
        "0.5",
        "--seeds",
        "1",
        "--targets",
        "12",
        "--touches",
        "2",
    ]
    assert main(argv) == 0
    table = (out / "calibration.md").read_text()
    for method in (
        "ours: policy, tip-paired",
        "Tsai",
        "Park",
        "Horaud",
        "Andreff",
        "Daniilidis",
        "Shah",
        "Li",
    ):
        assert f"| {method} |" in table
    assert (out / "calibration.png").stat().st_size > 10_000
    rows = json.loads((out / "calibration_rows.json").read_text())
    assert len(rows) == 2 * 10  # two noise levels, ten methods, one seed


def test_the_weighted_fit_is_exact_without_noise_and_judges_outliers_in_their_own_noise():
    """Pairs seen with 0.7 mm of noise along the line of sight and 0.02 mm across, six of them
    moved 1.5 mm across it. The Euclidean rule, one scale for every direction, rejects clean pairs
    for their depth noise along with the six; the Mahalanobis rule rejects exactly the six (30 sigma
    in their own noise), and the weighted fit lands far closer."""
    rng = np.random.default_rng(4)
    T_base_cam = random_transform(rng)
    p_cam_m = rng.uniform(-0.3, 0.3, (100, 3)) + [0.0, 0.0, 1.7]
    ray = p_cam_m / np.linalg.norm(p_cam_m, axis=1, keepdims=True)
    cov_cam_m2 = (0.7e-3**2 - 0.02e-3**2) * np.einsum("ni,nj->nij", ray, ray) + 0.02e-3**2 * np.eye(3)
    exact = fit_rigid_weighted(p_cam_m, transform(T_base_cam, p_cam_m), cov_cam_m2)
    assert np.allclose(exact.T_base_cam, T_base_cam, atol=1e-9) and exact.inliers.all()

    seen_m = p_cam_m + np.array([rng.multivariate_normal(np.zeros(3), c) for c in cov_cam_m2])
    wrong = rng.choice(100, 6, replace=False)
    across = np.cross(ray[wrong], rng.normal(size=(6, 3)))
    seen_m[wrong] += 1.5e-3 * across / np.linalg.norm(across, axis=1, keepdims=True)
    p_base_m = transform(T_base_cam, p_cam_m)
    unweighted, weighted = fit_rigid(seen_m, p_base_m), fit_rigid_weighted(seen_m, p_base_m, cov_cam_m2)
    assert not unweighted.inliers[wrong].any() and (~unweighted.inliers).sum() > 6 + 2
    assert set(np.flatnonzero(~weighted.inliers)) == set(wrong)
    assert np.all(weighted.mahalanobis[wrong] > 20)
    for unweighted_error, weighted_error in zip(
        pose_errors(unweighted.T_base_cam, T_base_cam),
        pose_errors(weighted.T_base_cam, T_base_cam),
        strict=True,
    ):
        assert weighted_error < unweighted_error / 5
