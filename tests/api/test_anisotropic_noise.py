"""A camera whose depth is far noisier than its image (one camera and markers: 0.7 mm along the
optical axis, 0.02 mm across at 1.7 m), through ``/act`` and ``/calibrations`` with a covariance
per seen point: the done rule's promise in every direction of the error, the scalar form unchanged,
the refusals, the noise warning, the weighted calibration against Kabsch and its two kinds of
sigma, the all-or-none rule for samples, the client and the OpenAPI. Real app, real SQLite and
Redis (tests/conftest.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from services.calibration.fit import pose_errors
from services.cell.client import HandEyeClient, Sample, ServiceError
from services.robot import kinematics, workspace
from services.serving.done_rule import (
    DONE_CONFIDENCE,
    DONE_Z,
    done_threshold_m,
    farthest_seen_distance_mm,
)
from services.spec import CameraSpec, JobSpec
from services.task.camera import CameraPose
from services.task.env import HandEyeEnv, target_box
from tests.conftest import exact_arm, register_untrained_model


@pytest.fixture
def settings(settings):
    return exact_arm(settings)  # these cells' arms are the nominal UR10


ALONG_MM, ACROSS_MM = 0.7, 0.02  # one seen point's noise, 1 sigma, along the optical axis / across
COV_CAM_MM2 = np.diag([ACROSS_MM**2, ACROSS_MM**2, ALONG_MM**2])  # camera frame: z is the optical axis
S_MM2 = 2 * COV_CAM_MM2  # the seen error's: target and tip, each seen with COV_CAM_MM2
TOLERANCE_MM = 5.0
SPEC = {"dimension": 3, "sim": "physics", "eval_episodes": 10, "tolerance_m": 0.005}


# -- the done rule -------------------------------------------------------------------------------------


def test_the_farthest_point_of_the_noise_ellipsoid_is_found_exactly():
    """Against the largest distance among 100,000 points of the ellipsoid's surface, for random
    covariances and errors, and the hard cases: e = 0, e across the noisiest axis, a singular S,
    no noise. With isotropic noise the margin is today's z sqrt(2) sigma."""
    rng = np.random.default_rng(1)
    cases = [(np.zeros(3), S_MM2), (np.array([3.0, 0.0, 0.0]), S_MM2), (np.array([0.0, 0.0, 2.0]), S_MM2)]
    cases += [
        (np.array([0.3, 0.0, 0.0]), np.diag([0.0, 0.0, 0.49])),
        (np.array([1.0, 2.0, 0.0]), np.zeros((3, 3))),
    ]
    for _ in range(60):
        A = rng.normal(size=(3, 3)) * rng.uniform(0.0, 1.0, 3)
        cases.append((rng.normal(size=3) * rng.uniform(0.0, 5.0), A @ A.T))
    for e_mm, S in cases:
        farthest_mm = float(farthest_seen_distance_mm(e_mm, S))
        lam, Q = np.linalg.eigh(S * DONE_Z**2)
        w = rng.normal(size=(100_000, 3))
        surface_mm = (
            e_mm + (w / np.linalg.norm(w, axis=1, keepdims=True)) @ (Q * np.sqrt(np.clip(lam, 0, None))).T
        )
        sampled_mm = float(np.linalg.norm(surface_mm, axis=1).max())
        assert sampled_mm <= farthest_mm + 1e-9 and sampled_mm >= farthest_mm * (1 - 2e-3) - 1e-9, (e_mm, S)
        assert farthest_seen_distance_mm(np.stack([e_mm, e_mm]), S)[1] == pytest.approx(
            farthest_mm, abs=1e-12
        )
    e_mm = np.array([3.0, 1.0, 0.5])
    isotropic_margin_mm = farthest_seen_distance_mm(e_mm, 2 * 0.5**2 * np.eye(3)) - np.linalg.norm(e_mm)
    assert isotropic_margin_mm == pytest.approx(TOLERANCE_MM - done_threshold_m(0.005, 0.5) * 1000, abs=1e-12)


def _sightings_mm(rng: np.random.Generator, e_true_mm: np.ndarray, cov_mm2: np.ndarray, n: int) -> np.ndarray:
    """n seen errors: target and tip each seen with noise of covariance ``cov_mm2``."""
    noise = rng.multivariate_normal(np.zeros(3), cov_mm2, (2, n))
    return e_true_mm + noise[0] - noise[1]


def _unit(beta_deg: float) -> np.ndarray:
    """A direction ``beta_deg`` out of the image plane towards the optical axis (camera frame)."""
    b = math.radians(beta_deg)
    return np.array([math.cos(b), 0.0, math.sin(b)])


@pytest.mark.parametrize("beta_deg", [0, 15, 45, 90, "rotated"])
def test_a_tip_truly_at_the_tolerance_is_seen_done_at_most_1_percent_whatever_its_direction(beta_deg):
    """200,000 noisy sightings of a tip exactly at the 5 mm tolerance, its error across the optical
    axis (0 deg), along it (90) and between, and a camera whose noisy axis is turned off the error's
    plane ("rotated"): done in at most 1 - DONE_CONFIDENCE of them; farther out, less often; a tip
    on the target is done. Along the noisiest axis the rule is exact (1 % less a hair: the noise
    across is too small to lengthen the seen distance), so the sampled rate is held to 1 % within
    3 standard errors of sampling."""
    rng = np.random.default_rng([0, 1 if beta_deg == "rotated" else int(beta_deg)])
    n = 200_000
    if beta_deg == "rotated":
        R = Rotation.from_rotvec([0.4, -0.7, 0.2]).as_matrix()
        cov_mm2, a = R @ COV_CAM_MM2 @ R.T, _unit(30)
    else:
        cov_mm2, a = COV_CAM_MM2, _unit(beta_deg)
    S = 2 * cov_mm2

    def done_rate(true_distance_mm: float) -> float:
        seen_mm = _sightings_mm(rng, a * true_distance_mm, cov_mm2, n)
        return float(np.mean(farthest_seen_distance_mm(seen_mm, S) <= TOLERANCE_MM))

    at_tolerance = done_rate(TOLERANCE_MM)
    assert at_tolerance <= 1 - DONE_CONFIDENCE + 3 * math.sqrt(0.01 * 0.99 / n), at_tolerance
    if at_tolerance > 0:
        assert done_rate(TOLERANCE_MM + math.sqrt(a @ S @ a)) < at_tolerance / 3
    assert done_rate(0.0) > 0.99


def test_the_noise_along_the_seen_error_alone_would_say_done_far_too_often():
    """Why the margin is the ellipsoid's and not z sigma_u along the seen error: 15 deg out of the
    image plane, the depth noise that cancels the error's depth leaves a seen error across the axis,
    where sigma_u is 0.03 mm. That rule says done for over 5 % of the sightings of a tip at the
    tolerance (10.6 % measured); the ellipsoid for none of them."""
    rng = np.random.default_rng(2)
    seen_mm = _sightings_mm(rng, _unit(15) * TOLERANCE_MM, COV_CAM_MM2, 200_000)
    distance_mm = np.linalg.norm(seen_mm, axis=1)
    u = seen_mm / distance_mm[:, None]
    sigma_u_mm = np.sqrt(np.einsum("ni,ij,nj->n", u, S_MM2, u))
    assert np.mean(distance_mm <= TOLERANCE_MM - DONE_Z * sigma_u_mm) > 0.05
    assert np.mean(farthest_seen_distance_mm(seen_mm, S_MM2) <= TOLERANCE_MM) <= 0.001


# -- /act --------------------------------------------------------------------------------------------


@pytest.fixture
def model_id(client) -> str:
    return register_untrained_model(client.app.state.sessions, {**SPEC, "camera": {"noise_mm": 0.2}})


def _at_home(spec: dict = SPEC) -> tuple[dict, np.ndarray]:
    """A body at the model's home pose without a target, and the tip as the camera sees it."""
    env = HandEyeEnv(spec)
    env.reset(seed=3)
    tip_cam_m = env.camera.to_camera(env.sim.tip_base_m())
    return {
        "tip_cam_m": tip_cam_m.tolist(),
        "joints_rad": env.sim.joints_rad().tolist(),
        "prev_action": None,
    }, tip_cam_m


def _act(client, model_id: str, e_cam_m, **extra):
    body, tip_cam_m = _at_home()
    return client.post(
        f"/models/{model_id}/act", json={**body, "target_cam_m": (tip_cam_m + e_cam_m).tolist(), **extra}
    )


def test_the_same_distance_is_done_across_the_optical_axis_and_not_along_it(client, model_id):
    both = {"target_cov_cam_mm2": COV_CAM_MM2.tolist(), "tip_cov_cam_mm2": COV_CAM_MM2.tolist()}
    across = _act(client, model_id, [0.004, 0.0, 0.0], **both).json()
    along = _act(client, model_id, [0.0, 0.0, 0.004], **both).json()
    assert across["done"] is True and along["done"] is False
    assert across["noise_along_error_mm"] == pytest.approx(math.sqrt(2) * ACROSS_MM)
    assert along["noise_along_error_mm"] == pytest.approx(math.sqrt(2) * ALONG_MM)
    # Along the noisiest axis the margin is z sigma_u; across it, more: the noise turns the error.
    assert along["done_margin_mm"] == pytest.approx(DONE_Z * along["noise_along_error_mm"])
    assert across["done_margin_mm"] > 5 * DONE_Z * across["noise_along_error_mm"]
    for answer, e_mm in ((across, [4.0, 0, 0]), (along, [0, 0, 4.0])):
        margin_mm = farthest_seen_distance_mm(np.array(e_mm), S_MM2) - 4.0
        assert answer["done_margin_mm"] == pytest.approx(margin_mm, abs=1e-9)
        assert answer["done_threshold_m"] == pytest.approx(0.005 - margin_mm / 1000, abs=1e-12)
        assert answer["camera_noise_mm"] is None and answer["training_noise_mm"] == 0.2
    # A tip on the target: no direction, the margin of the noisiest one.
    on = _act(client, model_id, [0.0, 0.0, 0.0], **both).json()
    assert on["done"] is True and on["noise_along_error_mm"] == pytest.approx(math.sqrt(2) * ALONG_MM)


def test_the_scalar_form_is_unchanged_and_an_isotropic_covariance_is_the_same_rule(client, model_id):
    e_cam_m = [0.003, -0.001, 0.002]
    scalar = _act(client, model_id, e_cam_m, camera_noise_mm=0.5).json()
    assert scalar["done_threshold_m"] == done_threshold_m(0.005, 0.5)
    assert scalar["noise_along_error_mm"] == math.sqrt(2) * 0.5
    assert scalar["done_margin_mm"] == DONE_Z * math.sqrt(2) * 0.5 and scalar["camera_noise_mm"] == 0.5
    default = _act(client, model_id, e_cam_m).json()  # the training noise, 0.2 mm
    assert default["done_threshold_m"] == done_threshold_m(0.005, 0.2) and default["camera_noise_mm"] == 0.2
    isotropic = (0.25 * np.eye(3)).tolist()
    for extra in (
        {"target_cov_cam_mm2": isotropic, "tip_cov_cam_mm2": isotropic},
        {"tip_cov_cam_mm2": isotropic, "camera_noise_mm": 0.5},  # the scalar covers the target
    ):
        same = _act(client, model_id, e_cam_m, **extra).json()
        assert same["done_threshold_m"] == pytest.approx(scalar["done_threshold_m"], abs=1e-12)
        assert same["noise_along_error_mm"] == pytest.approx(scalar["noise_along_error_mm"], abs=1e-12)
        assert same["joint_goals_rad"] == scalar["joint_goals_rad"] and same["done"] == scalar["done"]
    assert same["camera_noise_mm"] == 0.5
    # One covariance, and the other point at the training noise.
    one = _act(client, model_id, [0.004, 0.0, 0.0], tip_cov_cam_mm2=COV_CAM_MM2.tolist()).json()
    S = COV_CAM_MM2 + 0.2**2 * np.eye(3)
    assert one["done_margin_mm"] == pytest.approx(farthest_seen_distance_mm(np.array([4.0, 0, 0]), S) - 4.0)
    assert one["camera_noise_mm"] == 0.2


@pytest.mark.parametrize(
    ("cov", "words"),
    [
        ([[1.0, 0.5, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], "not symmetric: entries [0][1] and [1][0]"),
        ([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]], "not positive semi-definite"),
        ([[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]], "smallest eigenvalue is -1 mm^2"),
        ([[2000.0, 1000.0, 0], [1000.0, 2000.0, 0], [0, 0, 1.0]], "largest eigenvalue is 3000 mm^2"),
        ([[1e300, 0, 0], [0, 1.0, 0], [0, 0, 1.0]], "(50 mm)^2 = 2500 mm^2"),
        ([[1.0, 0, 0], [0, 1.0, 0]], ""),
        ([[1.0, 0, 0], [0, 1.0, 0], [0, 0, float("nan")]], ""),
    ],
)
def test_a_covariance_that_is_not_one_is_refused_naming_the_field(client, model_id, cov, words):
    import json

    body, tip_cam_m = _at_home()
    for field in ("target_cov_cam_mm2", "tip_cov_cam_mm2"):
        content = json.dumps({**body, "target_cam_m": (tip_cam_m + 0.004).tolist(), field: cov})
        r = client.post(
            f"/models/{model_id}/act", content=content, headers={"Content-Type": "application/json"}
        )
        assert r.status_code == 422, r.text
        assert {e["field"].split(".")[0] for e in r.json()["detail"]} == {field}
        assert words in r.json()["message"]


def test_a_margin_that_eats_the_tolerance_is_refused_on_the_field_that_carries_it(client):
    """A 2 mm model: the depth noise's margin, 2.326 x 0.99 = 2.30 mm, is more than the tolerance,
    so no seen error could be done, however small and whichever its direction. Declared as the
    camera's scalar noise that is every sighting: refused. Sent as one sighting's covariance it is
    that sighting (the next may see more markers, from nearer): answered, not done, and said so."""
    model_id = register_untrained_model(client.app.state.sessions, {**SPEC, "tolerance_m": 0.002})
    quiet = (ACROSS_MM**2 * np.eye(3)).tolist()
    for extra, field in (
        ({"target_cov_cam_mm2": quiet, "tip_cov_cam_mm2": (2 * COV_CAM_MM2).tolist()}, "tip_cov_cam_mm2"),
        ({"target_cov_cam_mm2": (2 * COV_CAM_MM2).tolist(), "tip_cov_cam_mm2": quiet}, "target_cov_cam_mm2"),
    ):
        r = _act(client, model_id, [0.0005, 0.0, 0.0], **extra)
        assert r.status_code == 200 and r.json()["done"] is False, r.text
        warning = r.json()["noise_warning"]
        for words in ("cannot certify done", "along its noisiest direction", "tolerance of 2 mm", field):
            assert words in warning, warning
    r = _act(client, model_id, [0.0005, 0.0, 0.0], tip_cov_cam_mm2=quiet, camera_noise_mm=1.0)
    assert r.status_code == 422, r.text
    assert [e["field"] for e in r.json()["detail"]] == ["camera_noise_mm"]
    msg = r.json()["message"]
    for words in ("along its noisiest direction", "margin of", "tolerance of 2 mm", "frames per sighting"):
        assert words in msg, msg
    assert "tolerance above" in msg
    # At 5 mm the same noise is answered; a step that cannot be certified is simply not done.
    ok = _act(
        client,
        register_untrained_model(client.app.state.sessions, SPEC),
        [0.0, 0.0, 0.0029],
        target_cov_cam_mm2=COV_CAM_MM2.tolist(),
        tip_cov_cam_mm2=COV_CAM_MM2.tolist(),
    )
    assert ok.status_code == 200 and ok.json()["done"] is False


def test_noise_beyond_the_training_noise_is_said_in_the_answer(client, model_id):
    """The model was trained at 0.2 mm: a warning past 1.5x and 0.1 mm more, none within."""
    assert _act(client, model_id, [0.01, 0, 0]).json()["noise_warning"] is None  # the training noise
    assert _act(client, model_id, [0.01, 0, 0], camera_noise_mm=0.28).json()["noise_warning"] is None
    assert _act(client, model_id, [0.01, 0, 0], camera_noise_mm=0.05).json()["noise_warning"] is None
    warning = _act(client, model_id, [0.01, 0, 0], camera_noise_mm=0.5).json()["noise_warning"]
    for words in ("0.5 mm per axis", "2.5x the 0.2 mm", "frames per sighting", "camera.noise_mm 0.5"):
        assert words in warning, warning
    # Covariances: the RMS over the axes of both points' noise, sqrt((2 x (0.0008 + 0.49)) / 6).
    both = {"target_cov_cam_mm2": COV_CAM_MM2.tolist(), "tip_cov_cam_mm2": COV_CAM_MM2.tolist()}
    warning = _act(client, model_id, [0.01, 0, 0], **both).json()["noise_warning"]
    assert "0.404 mm per axis" in warning and "RMS over the axes" in warning and "2.0x the 0.2 mm" in warning
    # A model trained without noise: 0.05 mm is no warning (less than 0.1 mm more), 0.2 mm is.
    noiseless = register_untrained_model(client.app.state.sessions, SPEC)
    assert _act(client, noiseless, [0.01, 0, 0], camera_noise_mm=0.05).json()["noise_warning"] is None
    answer = _act(client, noiseless, [0.01, 0, 0], camera_noise_mm=0.2).json()
    assert answer["training_noise_mm"] == 0.0 and "noiseless camera" in answer["noise_warning"]


def test_the_client_sends_the_covariances(client, model_id):
    body, tip_cam_m = _at_home()
    api = HandEyeClient(http=client)
    answer = api.act(
        model_id,
        tip_cam_m + [0.004, 0, 0],
        body["tip_cam_m"],
        body["joints_rad"],
        target_cov_cam_mm2=COV_CAM_MM2,
        tip_cov_cam_mm2=COV_CAM_MM2,
    )
    assert answer["done"] is True and answer["camera_noise_mm"] is None
    with pytest.raises(ValueError, match="3x3"):
        api.act(model_id, tip_cam_m, tip_cam_m, body["joints_rad"], tip_cov_cam_mm2=np.eye(2))
    with pytest.raises(ServiceError, match="tip_cov_cam_mm2: Value error, not symmetric"):
        api.act(model_id, tip_cam_m, tip_cam_m, body["joints_rad"], tip_cov_cam_mm2=np.triu(np.ones((3, 3))))


# -- /calibrations -------------------------------------------------------------------------------------

BOX_LO_M, BOX_HI_M = target_box(JobSpec())
Q_HOME_RAD = workspace.home_joints_rad(3)


def anisotropic_samples(camera: CameraPose, seed: int, n: int = 60, arm_noise_mm: float = 0.0) -> list[dict]:
    """A client's samples at random points of the 3-D box, seen 1.7 m away with COV_CAM_MM2 (and,
    with ``arm_noise_mm``, the arm off its joints' tip by that much per axis: its repeatability),
    each with its covariance."""
    rng = np.random.default_rng([seed, 5])
    samples = []
    for p_base_m in rng.uniform(BOX_LO_M, BOX_HI_M, (n, 3)):
        q_rad = kinematics.ik(p_base_m, Q_HOME_RAD)
        tip_base_m = kinematics.fk(q_rad)[0] + rng.normal(0.0, arm_noise_mm * 1e-3, 3)
        tip_cam_m = camera.to_camera(tip_base_m) + rng.multivariate_normal(np.zeros(3), COV_CAM_MM2 * 1e-6)
        samples.append(
            {
                "tip_cam_m": tip_cam_m.tolist(),
                "joints_rad": q_rad.tolist(),
                "tip_cov_cam_mm2": COV_CAM_MM2.tolist(),
            }
        )
    return samples


def _camera(seed: int) -> CameraPose:
    rng = np.random.default_rng([seed, 99])
    return CameraSpec().pose().moved(rng.uniform(-10, 10, 3), rng.uniform(-0.1, 0.1, 3))


def _without_covariances(samples: list[dict]) -> list[dict]:
    return [{k: v for k, v in s.items() if k != "tip_cov_cam_mm2"} for s in samples]


def _errors(record: dict, camera: CameraPose) -> tuple[float, float]:
    return pose_errors(np.asarray(record["T_base_cam"], float), camera.T_base_cam)


def test_the_weighted_fit_is_several_times_closer_to_the_truth_than_kabsch(client):
    """Depth noise 35x the noise across the image: Kabsch weighs every direction alike, the
    weighted fit trusts each sighting where it is good. Median over 5 cells (measured: 13x closer
    in rotation and in camera position; 5x with 0.05 mm of arm noise on top)."""
    weighted, kabsch = [], []
    for seed in range(5):
        camera = _camera(seed)
        samples = anisotropic_samples(camera, seed)
        assert np.linalg.norm(camera.to_camera(kinematics.fk(samples[0]["joints_rad"])[0])) > 1.4
        r = client.post("/calibrations", json={"samples": samples})
        assert r.status_code == 201, r.text
        weighted.append(_errors(r.json(), camera))
        kabsch.append(
            _errors(
                client.post("/calibrations", json={"samples": _without_covariances(samples)}).json(), camera
            )
        )
    ratio = np.median(kabsch, axis=0) / np.median(weighted, axis=0)
    assert np.all(ratio >= 3.0), (ratio, kabsch, weighted)


def test_weighted_sigmas_cover_the_true_error_over_20_cells(client):
    """Both kinds of sigma, with the arm's 0.05 mm that ARM_SIGMA_MM allows for: the true errors
    within 3 sigma in at least 18 of 20 cells, and the sigmas the size of the errors (median ratio
    between 1/3 and 3). The bootstrap stays the main one: with 0.15 mm of arm noise, which the
    covariances do not say, the model sigmas covered 60 % of 60 cells and the bootstrap all."""
    covered = {"bootstrap": 0, "model": 0}
    ratios: dict[str, list] = {"bootstrap": [], "model": []}
    for seed in range(20):
        camera = _camera(100 + seed)
        record = client.post(
            "/calibrations", json={"samples": anisotropic_samples(camera, seed, arm_noise_mm=0.05)}
        ).json()
        assert record["sigma_method"] == "bootstrap" and record["bootstrap_resamples"] == 200
        rotation_error_deg, translation_error_mm = _errors(record, camera)
        for kind, suffix in (("bootstrap", ""), ("model", "_model")):
            rotation_sigma_deg = record[f"rotation_sigma{suffix}_deg"]
            translation_sigma_mm = record[f"translation_sigma{suffix}_mm"]
            covered[kind] += (
                rotation_error_deg <= 3 * rotation_sigma_deg
                and translation_error_mm <= 3 * translation_sigma_mm
            )
            ratios[kind].append(
                (rotation_error_deg / rotation_sigma_deg, translation_error_mm / translation_sigma_mm)
            )
    for kind in covered:
        assert covered[kind] >= 18, (kind, covered)
        median = np.median(ratios[kind], axis=0)
        assert np.all(median > 1 / 3) and np.all(median < 3), (kind, median)


def test_covariances_on_some_samples_only_are_refused(client):
    samples = anisotropic_samples(_camera(0), seed=0, n=12)
    mixed = samples[:3] + _without_covariances(samples[3:5]) + samples[5:]
    r = client.post("/calibrations", json={"samples": mixed})
    assert r.status_code == 422, r.text
    errors = {e["field"]: e["msg"] for e in r.json()["detail"]}
    assert list(errors) == ["samples"]
    assert (
        "10 of 12 samples carry tip_cov_cam_mm2 and 2 do not (the first without: sample 3)"
        in errors["samples"]
    )
    assert "with every sample" in errors["samples"] and "or with none" in errors["samples"]
    bad = [dict(s) for s in samples]
    bad[4]["tip_cov_cam_mm2"] = [[1.0, 0, 0], [0, -1.0, 0], [0, 0, 1.0]]
    r = client.post("/calibrations", json={"samples": bad})
    assert r.status_code == 422 and "not positive semi-definite" in r.json()["detail"][0]["msg"]
    assert r.json()["detail"][0]["field"] == "samples.4.tip_cov_cam_mm2"
    assert client.get("/calibrations").json()["total"] == 0


def test_a_weighted_calibration_is_stored_with_its_covariances_and_read_back(client):
    camera = _camera(3)
    samples = anisotropic_samples(camera, seed=3, n=12)
    api = HandEyeClient(http=client)
    record = api.calibrate(
        [
            Sample(np.array(s["tip_cam_m"]), np.array(s["joints_rad"]), np.array(s["tip_cov_cam_mm2"]))
            for s in samples
        ]
    )
    assert record["samples"] == samples and record["n_inliers"] == 12
    assert record["rotation_sigma_model_deg"] > 0 and record["translation_sigma_model_mm"] > 0
    assert client.get(f"/calibrations/{record['id']}").json() == record  # the model sigmas derived again
    listed = client.get("/calibrations").json()["items"][0]
    assert listed["rotation_sigma_model_deg"] is None and listed["samples"] is None  # lists leave samples out
    unweighted = client.post("/calibrations", json={"samples": _without_covariances(samples)}).json()
    assert unweighted["rotation_sigma_model_deg"] is None and unweighted["translation_sigma_model_mm"] is None
    assert all("tip_cov_cam_mm2" not in s for s in unweighted["samples"])


# -- the schema ------------------------------------------------------------------------------------------


def test_the_openapi_shows_the_covariances_and_the_new_answer_fields(client):
    components = client.get("/openapi.json").json()["components"]["schemas"]
    act_in = components["ActIn"]["properties"]
    for field in ("target_cov_cam_mm2", "tip_cov_cam_mm2"):
        assert (
            "mm^2" in act_in[field]["description"]
            and "positive semi-definite" in act_in[field]["description"]
        )
        assert field not in components["ActIn"].get("required", [])
    act_out = components["ActOut"]["properties"]
    assert "along its own direction" in act_out["noise_along_error_mm"]["description"]
    assert "ellipsoid" in act_out["done_margin_mm"]["description"]
    assert "camera.noise_mm" in act_out["training_noise_mm"]["description"]
    assert "1.5x training_noise_mm" in act_out["noise_warning"]["description"]
    assert "null when both" in act_out["camera_noise_mm"]["description"]
    example = components["ActOut"]["examples"][0]
    assert set(example) == set(act_out)
    sample = components["CalibrationSample"]["properties"]["tip_cov_cam_mm2"]
    assert "every sample" in sample["description"] and "refused" in sample["description"]
    record = components["CalibrationRecordOut"]["properties"]
    assert "normal matrix" in record["rotation_sigma_model_deg"]["description"]
    assert (
        "Gauss-Newton" in client.get("/openapi.json").json()["paths"]["/calibrations"]["post"]["description"]
    )
