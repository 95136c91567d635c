"""New camera placements: training on random placements (``camera.randomise``), evaluation on
unseen ones, warm start from a registered model, and ``/predict`` saying whether a placement is
inside the model's trained range. The learning itself (success on 200 placements, warm start's
episode saving) is measured by benchmarks/bench_placements.py; these check the behaviour."""

from __future__ import annotations

import hashlib
import json
import pickle

import numpy as np
import pytest
from sqlalchemy import update

from services.learning import ppo
from services.learning.episodes import run_episodes
from services.learning.evaluation import evaluate_placements, random_placements
from services.learning.training import WarmStartMismatch, train
from services.registry.tables import Model
from services.spec import CameraRange, JobSpec
from services.task.camera import CameraPose
from services.task.env import HandEyeEnv
from tests.api.helpers import assert_422
from tests.conftest import TINY_JOB, register_untrained_model, untrained_policy

RANDOMISED_2D = {**TINY_JOB, "dimension": 2, "camera": {"randomise": {"rotation_deg": 20, "position_m": 0.1}}}


def nominal(spec: JobSpec) -> CameraPose:
    return CameraPose.from_quaternion(spec.camera.position_m, spec.camera.quaternion_wxyz)


def test_moved_and_offset_from_are_inverse():
    camera = nominal(JobSpec())
    moved = camera.moved([12.0, -7.5, 19.0], [0.05, -0.1, 0.02])
    rotation_deg, offset_m = moved.offset_from(camera)
    np.testing.assert_allclose(rotation_deg, [12.0, -7.5, 19.0], atol=1e-9)
    np.testing.assert_allclose(offset_m, [0.05, -0.1, 0.02], atol=1e-12)
    # the turn is about the camera's own axes: +z keeps the optical axis where it was
    roll = camera.moved([0.0, 0.0, 30.0], [0.0, 0.0, 0.0])
    np.testing.assert_allclose(roll.R_base_cam[:, 2], camera.R_base_cam[:, 2], atol=1e-12)
    # the convention the API documents: R = R_nominal Rz Ry Rx (extrinsic x-y-z about its axes)
    a, b, c = np.radians([12.0, -7.5, 19.0])
    Rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    Ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    Rz = np.array([[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]])
    np.testing.assert_allclose(moved.R_base_cam, camera.R_base_cam @ Rz @ Ry @ Rx, atol=1e-12)


def test_randomised_env_draws_a_placement_in_range_each_episode_reproducibly():
    spec = JobSpec.model_validate(RANDOMISED_2D)

    def offsets(seed):
        env = HandEyeEnv(spec)
        env.reset(seed=seed)
        seen = [env.camera.offset_from(env.nominal_camera)]
        for _ in range(30):
            env.reset()
            seen.append(env.camera.offset_from(env.nominal_camera))
        return np.array([r for r, _ in seen]), np.array([o for _, o in seen])

    rotation_deg, offset_m = offsets(3)
    assert np.abs(rotation_deg).max() <= 20 + 1e-9 and np.abs(offset_m).max() <= 0.1 + 1e-12
    assert len({tuple(np.round(r, 6)) for r in rotation_deg}) == len(rotation_deg)  # a new one each time
    assert np.abs(rotation_deg).max() > 10  # the range is used, not a sliver of it
    again_rotation_deg, again_offset_m = offsets(3)
    np.testing.assert_array_equal(rotation_deg, again_rotation_deg)
    np.testing.assert_array_equal(offset_m, again_offset_m)


def test_a_camera_given_to_reset_is_kept_even_when_the_spec_randomises():
    spec = JobSpec.model_validate(RANDOMISED_2D)
    env = HandEyeEnv(spec)
    given = nominal(spec).moved([5.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    env.reset(seed=0, options={"camera": given})
    env.reset()
    assert env.camera is given


def test_fixed_camera_spec_never_moves_the_camera():
    env = HandEyeEnv(JobSpec.model_validate(TINY_JOB))
    env.reset(seed=0)
    first = env.camera
    env.reset()
    assert env.camera is first


def test_run_episodes_puts_each_episode_on_its_own_camera():
    spec = JobSpec.model_validate({**TINY_JOB, "dimension": 2})
    policy, home = untrained_policy(spec), nominal(spec)
    env = HandEyeEnv(spec)
    targets = np.tile(env.box_lo_m + 0.8 * (env.box_hi_m - env.box_lo_m), (3, 1))
    turned = home.moved([0.0, 0.0, 40.0], [0.0, 0.0, 0.0])
    results = run_episodes(policy, spec, targets, [0, 0, 0], [home, turned, home])
    errors = [r["final_error_m"] for r in results]
    assert errors[0] == errors[2] != errors[1]


def test_evaluate_placements_counts_every_placement_and_target():
    spec = JobSpec.model_validate({**TINY_JOB, "dimension": 2})
    span = CameraRange(rotation_deg=20, position_m=0.1)
    report = evaluate_placements(untrained_policy(spec), spec, span, placements=4, targets=3, seed=7)
    assert report["episodes"] == 12 and report["placements"] == 4 and report["targets_per_placement"] == 3
    assert 0.0 <= report["placement_success_min"] <= 1.0
    assert report["range"] == {"rotation_deg": 20.0, "position_m": 0.1}
    # the placements are the seed's, and unseen ones: not the nominal camera
    cameras = random_placements(spec, 4, span, 7)
    assert all(np.abs(c.offset_from(nominal(spec))[0]).max() > 0.1 for c in cameras)


# -- warm start ------------------------------------------------------------------------------------


def test_warm_start_begins_from_the_model_at_the_end_of_its_schedules():
    spec = JobSpec.model_validate({**TINY_JOB, "dimension": 2})
    source = untrained_policy(spec)
    obs = np.random.default_rng(0).normal(size=(32, 5)).astype(np.float32)
    result = train(
        spec.model_copy(update={"budget": spec.budget.model_copy(update={"max_episodes": 1})}), init=source
    )
    assert isinstance(result.policy, ppo.PPOPolicy)
    # "achieved" exploration goes on from the std the source ended with (its own, within bounds)
    assert float(result.policy.net.log_std.mean()) == pytest.approx(float(source.net.log_std.mean()))
    scheduled = spec.model_copy(
        update={
            "ppo": spec.ppo.__class__(**{**vars(spec.ppo), "exploration": "scheduled"}),
            "budget": spec.budget.model_copy(update={"max_episodes": 1}),
        }
    )
    cfg = scheduled.ppo
    # a schedule starts at its end: a wide std would throw away the precision the policy has
    rescheduled = train(scheduled, init=source).policy
    assert isinstance(rescheduled, ppo.PPOPolicy)
    assert float(rescheduled.net.log_std.mean()) == pytest.approx(cfg.log_std_final)
    # one update at the schedule's final learning rate moves the actor a little, not to scratch
    drift = np.abs(result.policy.act(obs) - source.act(obs)).max()
    assert 0 < drift < 0.05
    assert result.metrics["warm_started"] is True


def test_warm_start_from_a_network_of_another_shape_says_what_differs():
    source = untrained_policy(JobSpec.model_validate({**TINY_JOB, "dimension": 2}))
    with pytest.raises(WarmStartMismatch, match="dimension 2.*this job has 1"):
        train(JobSpec.model_validate(TINY_JOB), init=source)


def test_cli_warm_start_from_a_model_of_another_dimension_is_a_message(tmp_path, capsys):
    from handeye.cli import main

    untrained_policy(JobSpec.model_validate({**TINY_JOB, "dimension": 2})).save(tmp_path / "policy.pt")
    (tmp_path / "spec.json").write_text(json.dumps(TINY_JOB))
    code = main(
        [
            "train",
            "--spec",
            str(tmp_path / "spec.json"),
            "--out",
            str(tmp_path / "out"),
            "--warm-start",
            str(tmp_path),
            "--quiet",
        ]
    )
    assert code == 2
    assert "cannot warm-start" in capsys.readouterr().err


def test_warm_start_job_naming_no_model_or_an_incompatible_one_is_422(client):
    model_2d = register_untrained_model(client.app.state.sessions, {**TINY_JOB, "dimension": 2})
    unknown = {**TINY_JOB, "warm_start": {"model_id": "0" * 32}}
    assert_422(client.post("/jobs", json=unknown), "warm_start.model_id", "no model", "GET /models")
    other_dimension = {**TINY_JOB, "warm_start": {"model_id": model_2d}}
    assert_422(client.post("/jobs", json=other_dimension), "warm_start.model_id", "dimension 2")
    not_ours = {**TINY_JOB, "dimension": 2, "algorithm": "sac", "warm_start": {"model_id": model_2d}}
    assert client.post("/jobs", json=not_ours).status_code == 422
    malformed = {**TINY_JOB, "warm_start": {"model_id": "not-an-id"}}
    assert_422(client.post("/jobs", json=malformed), "warm_start.model_id")
    good = {**TINY_JOB, "dimension": 2, "warm_start": {"model_id": model_2d}}
    assert client.post("/jobs", json=good).status_code == 202


def test_warm_start_from_a_model_whose_weights_are_corrupt_is_422(client):
    """Issue "Hardening", D8: it was accepted and failed in the worker."""
    model_2d = register_untrained_model(client.app.state.sessions, {**TINY_JOB, "dimension": 2})
    with client.app.state.sessions() as session:
        session.execute(update(Model).where(Model.id == model_2d).values(weights=b"not the weights"))
        session.commit()
    job = {**TINY_JOB, "dimension": 2, "warm_start": {"model_id": model_2d}}
    assert_422(client.post("/jobs", json=job), "warm_start.model_id", "cannot warm-start", "sha256")
    assert client.app.state.queue.count == 0


def test_warm_start_from_stored_bytes_that_are_no_policy_is_422_even_with_their_hash(client):
    """Issue 24, 4: bytes whose sha256 was updated with them were accepted and failed in the worker."""
    model_2d = register_untrained_model(client.app.state.sessions, {**TINY_JOB, "dimension": 2})
    job = {**TINY_JOB, "dimension": 2, "warm_start": {"model_id": model_2d}}
    for junk in (b"not the weights", pickle.dumps({"format": "something else"})):
        with client.app.state.sessions() as session:
            digest = hashlib.sha256(junk).hexdigest()
            session.execute(
                update(Model).where(Model.id == model_2d).values(weights=junk, weights_sha256=digest)
            )
            session.commit()
        assert_422(client.post("/jobs", json=job), "warm_start.model_id", "not a policy file")
    assert client.app.state.queue.count == 0


# -- /predict with a placement -------------------------------------------------------------------


def _predict(client, model_id: str, camera: CameraPose, target_base_m) -> dict:
    params = {
        "model_id": model_id,
        "target": ",".join(map(str, camera.to_camera(np.asarray(target_base_m)))),
        "camera_position_m": ",".join(map(str, camera.position_m)),
        "camera_quaternion_wxyz": ",".join(map(str, _quaternion(camera))),
    }
    r = client.get("/predict", params=params)
    assert r.status_code == 200, r.text
    return r.json()["placement"]


def _quaternion(camera: CameraPose):
    from services.task.camera import quaternion_from_R

    return quaternion_from_R(camera.R_base_cam)


def test_predict_says_whether_the_placement_is_inside_the_trained_range(client):
    sessions = client.app.state.sessions
    fixed = register_untrained_model(sessions, {**TINY_JOB, "dimension": 2})
    randomised = register_untrained_model(sessions, RANDOMISED_2D)
    spec = JobSpec.model_validate(RANDOMISED_2D)
    home = nominal(spec)
    env = HandEyeEnv(spec)
    target = (env.box_lo_m + env.box_hi_m) / 2

    assert _predict(client, fixed, home, target)["inside_trained_range"] is True
    moved = home.moved([15.0, 0.0, -5.0], [0.1, 0.0, 0.0])
    placement = _predict(client, fixed, moved, target)
    assert placement["inside_trained_range"] is False
    np.testing.assert_allclose(placement["rotation_deg"], [15.0, 0.0, -5.0], atol=1e-6)
    np.testing.assert_allclose(placement["offset_m"], [0.1, 0.0, 0.0], atol=1e-9)
    assert placement["trained_range"] == {"rotation_deg": 0.0, "position_m": 0.0}

    assert _predict(client, randomised, moved, target)["inside_trained_range"] is True
    too_far = home.moved([25.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    outside = _predict(client, randomised, too_far, target)
    assert outside["inside_trained_range"] is False
    assert outside["trained_range"] == {"rotation_deg": 20.0, "position_m": 0.1}
