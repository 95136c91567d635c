"""The calibration maths at the service's sample limit (issue 35, 1): the camera check and the
weighted fit in O(n) memory, the check's Woodbury statistic equal to the dense one it replaces,
and every long loop stopped by a request's work limit."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest
from scipy.linalg import block_diag

from services.calibration.check import check_camera
from services.calibration.fit import (
    bootstrap_pose_sigma,
    fit_rigid_weighted,
    normal_matrix,
    pair_jacobians,
    pair_weights,
)
from services.calibration.samples import fit_samples
from services.work_limit import WorkLimit, WorkStopped, checkpoint, limited
from tests.api.calibration_cells import cell_samples, true_camera

DEPTH_COV_MM2 = np.diag([0.0004, 0.0004, 0.49])  # one camera and markers: 0.02 mm across, 0.7 along


def samples(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(seen tips (n, 3), tips from the joints (n, 3), covariances (n, 3, 3) m^2, T_base_cam)."""
    camera = true_camera()
    rng = np.random.default_rng(seed)
    base = rng.uniform([-0.9, -0.4, -0.4], [-0.5, 0.2, 0.2], (n, 3))
    cov_m2 = np.broadcast_to(DEPTH_COV_MM2 * 1e-6, (n, 3, 3)) * rng.uniform(0.5, 2.0, (n, 1, 1))
    seen = np.array([camera.to_camera(p) for p in base])
    seen += np.einsum("nij,nj->ni", np.linalg.cholesky(cov_m2), rng.normal(size=(n, 3)))
    return seen, base, cov_m2, camera.T_base_cam


def test_the_check_statistic_is_the_dense_one():
    """r^T S^-1 r through Woodbury equals the dense S = J C J^T + block_diag(noise) it replaces."""
    seen, base, cov_m2, T = samples(40, seed=1)
    stored, new = slice(0, 30), slice(30, 40)
    result = check_camera(T, seen[stored], cov_m2[stored], seen[new], base[new], cov_m2[new])
    R, t = T[:3, :3], T[:3, 3]
    C = np.linalg.inv(normal_matrix(seen[stored] @ R.T, pair_weights(R, cov_m2[stored])))
    q = seen[new] @ R.T
    r = (q + t - base[new]).reshape(-1)
    J = pair_jacobians(q).reshape(-1, 6)
    S = J @ C @ J.T + block_diag(*np.linalg.inv(pair_weights(R, cov_m2[new])))
    assert result.statistic == pytest.approx(float(r @ np.linalg.solve(S, r)), rel=1e-9)
    blocks = [slice(3 * i, 3 * i + 3) for i in range(10)]
    own = [float(np.sqrt(r[b] @ np.linalg.solve(S[b, b], r[b]))) for b in blocks]
    assert result.mahalanobis == pytest.approx(own, rel=1e-9)


def test_a_check_of_ten_thousand_samples_stays_small():
    """The dense S of 10,000 new samples is 30,000 x 30,000 (7.2 GB); the check needs megabytes."""
    seen, base, cov_m2, T = samples(20_000, seed=2)
    tracemalloc.start()
    try:
        result = check_camera(
            T, seen[:10_000], cov_m2[:10_000], seen[10_000:], base[10_000:], cov_m2[10_000:]
        )
        _, peak_bytes = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert result.dof == 30_000 and not result.moved
    assert peak_bytes < 200e6, f"{peak_bytes / 1e6:.0f} MB"


def test_a_weighted_fit_of_ten_thousand_samples_stays_small():
    seen, base, cov_m2, _ = samples(10_000, seed=3)
    tracemalloc.start()
    try:
        fit = fit_rigid_weighted(seen, base, cov_m2)
        sigma = bootstrap_pose_sigma(seen, base, fit.T_base_cam, resamples=20, cov_cam_m2=cov_m2)
        _, peak_bytes = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert fit.inliers.sum() > 9_900 and sigma.resamples == 20
    assert peak_bytes < 200e6, f"{peak_bytes / 1e6:.0f} MB"


def test_a_limit_stops_the_fit_and_nothing_outside_it():
    checkpoint()  # no limit in this context: nothing to stop
    records = cell_samples(true_camera(), seed=4, n=200)
    tip_cam_m = np.array([s["tip_cam_m"] for s in records])
    joints_rad = np.array([s["joints_rad"] for s in records])
    with limited(WorkLimit(0.0)), pytest.raises(WorkStopped, match="past its limit of 0 s") as stopped:
        fit_samples(tip_cam_m, joints_rad)
    assert not stopped.value.abandoned
    limit = WorkLimit(3600.0)
    limit.abandon()
    with limited(limit), pytest.raises(WorkStopped, match="client went away") as stopped:
        fit_samples(tip_cam_m, joints_rad, tip_cov_cam_mm2=np.broadcast_to(DEPTH_COV_MM2, (200, 3, 3)))
    assert stopped.value.abandoned
    assert fit_samples(tip_cam_m, joints_rad)["n_inliers"] >= 195  # and outside, it runs to the end
