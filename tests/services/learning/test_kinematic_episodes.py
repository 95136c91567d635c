"""The array episode of ``/predict`` (services/learning/kinematic_episodes.py) is the environment's kinematic
episode, step for step, for every shaping and dimension: the same joints, tip, steps and verdict
as ``HandEyeEnv`` with ``sim="kinematic"`` reset with the same seed, to float64's last bits."""

from __future__ import annotations

import io
from typing import Any, get_args

import numpy as np
import pytest

from api.schemas.predict import PredictSim
from services.learning.episodes import StepCounts, episode_seeds, run_episodes
from services.learning.evaluation import held_out_targets
from services.learning.kinematic_episodes import run_kinematic
from services.learning.policy import act_padded
from services.learning.ppo import ActorCritic, PPOPolicy
from services.robot import kinematics
from services.serving.loaded_model import SIMS, LoadedModel, load_model
from services.serving.predict import predict
from services.spec import JobSpec
from services.task.env import HandEyeEnv, free_axes, target_box
from services.task.shaping import ActionFunction, tier, tiers

SPECS: dict[str, dict[str, Any]] = {
    "3d-dass": {"dimension": 3},
    "2d-static-noisy": {
        "dimension": 2,
        "shaping": {"reward": "static", "action": "static"},
        "camera": {"noise_mm": 0.5},
    },
    "1d-adaptive": {"dimension": 1, "shaping": {"reward": "adaptive", "action": "adaptive"}},
    "3d-dass-short": {"dimension": 3, "max_steps": 4, "tolerance_m": 0.01},
}


class Steering:
    """An actor that moves 70 % of the seen error each step (the camera's rotation known): its
    episodes end at different steps, where an untrained network's all run to the limit."""

    def __init__(self, spec: JobSpec):
        lo, hi = target_box(spec)
        self.cam_to_action = 0.7 * spec.camera.pose().R_base_cam[list(free_axes(lo, hi)), :]

    def act(self, obs: np.ndarray) -> np.ndarray:
        return np.clip(obs[:, :3] @ self.cam_to_action.T, -1.0, 1.0).astype(np.float32)


def _env_episode(policy: Steering, spec: JobSpec, target_base_m: np.ndarray, seed: int) -> dict:
    env = HandEyeEnv(spec.model_copy(update={"sim": "kinematic"}))
    obs, _ = env.reset(seed=seed, options={"target_base_m": target_base_m, "camera": spec.camera.pose()})
    while True:
        obs, _, terminated, truncated, info = env.step(act_padded(policy, obs[None])[0])
        if terminated or truncated:
            return info


@pytest.mark.parametrize("per_episode_seeds", [False, True])
@pytest.mark.parametrize("name", SPECS)
def test_the_array_episode_is_the_environments(name, per_episode_seeds):
    """With one seed for all (/predict) or one per episode (the stop rule's screen, which then
    draws each episode's own camera noise and static exploration, as the environments do)."""
    spec = JobSpec.model_validate(SPECS[name])
    policy = Steering(spec)
    targets = held_out_targets(spec, 40, seed=5)
    lo, hi = target_box(spec)
    action_fn = ActionFunction(spec.shaping, lo, hi, free_axes(lo, hi))
    seeds = range(11, 11 + len(targets)) if per_episode_seeds else [11] * len(targets)
    counts = StepCounts()
    episodes = run_kinematic(
        policy, spec, action_fn, targets, [spec.camera.pose()] * len(targets), seeds, counts
    )
    assert counts.policy_calls == max(e["steps"] for e in episodes)
    assert counts.env_steps == sum(e["steps"] for e in episodes)
    for target, got, seed in zip(targets, episodes, seeds, strict=True):
        want = _env_episode(policy, spec, target, seed=seed)
        assert (got["steps"], got["success"]) == (want["steps"], want["success"])
        np.testing.assert_allclose(got["joints_rad"], want["joints_rad"], atol=1e-9)
        np.testing.assert_allclose(got["tip_base_m"], want["tip_base_m"], atol=1e-9)
        assert got["final_error_m"] == pytest.approx(want["ttd_m"], abs=1e-9)
    if spec.shaping.action != "static":  # eq. (4)'s goals are absolute: this actor never arrives
        steps = {e["steps"] for e in episodes}
        assert len(steps) > 1 and any(e["success"] for e in episodes), steps


@pytest.mark.parametrize("tool_offset_m", [kinematics.TOOL_OFFSET_M, np.array([0.03, -0.02, 0.1])])
def test_the_array_kinematics_are_the_scalar_ones(tool_offset_m):
    """ik_batch and fk_batch are written out for the vertical needle (no 4x4 products, no Euler
    decomposition): the same joints and tips as the scalar ik and fk, for the needle and for an
    off-axis tool, reachable or not."""
    rng = np.random.default_rng(0)
    spec = JobSpec()
    lo, hi = target_box(spec)
    goals = rng.uniform(lo - 0.05, hi + 0.05, (500, 3))
    goals[:10] = rng.uniform(-3, 3, (10, 3))  # most out of reach
    q_near = HandEyeEnv(spec).q_home_rad + rng.normal(0, 0.3, (500, 6))
    q, reachable = kinematics.ik_batch(goals, q_near, tool_offset_m)
    for goal, near, q_row, ok in zip(goals, q_near, q, reachable, strict=True):
        try:
            expected = kinematics.ik(goal, near, tool_offset_m=tool_offset_m)
        except kinematics.Unreachable:
            assert not ok and np.array_equal(q_row, near)
            continue
        assert ok
        np.testing.assert_allclose(q_row, expected, atol=1e-12)
    assert 0 < (~reachable).sum() < 20
    anywhere = rng.uniform(-2 * np.pi, 2 * np.pi, (500, 6))
    for q_row in (q, anywhere):
        tips = np.array([kinematics.fk(row, tool_offset_m)[0] for row in q_row])
        np.testing.assert_allclose(kinematics.fk_batch(q_row, tool_offset_m), tips, atol=1e-12)


def test_the_api_offers_the_sims_the_batcher_runs():
    assert get_args(PredictSim) == SIMS


def _loaded(spec_json: dict) -> LoadedModel:
    """A model loaded for serving: an untrained policy of ours for this spec."""
    spec = JobSpec.model_validate(spec_json)
    env = HandEyeEnv(spec)
    policy = PPOPolicy(
        ActorCritic(env.observation_space.shape[0], env.action_space.shape[0]), spec.model_dump(mode="json")
    )
    weights = io.BytesIO()
    policy.save(weights)
    return load_model("b" * 32, "sha", weights.getvalue())


def test_physics_answers_run_the_servo_simulator_whatever_sim_the_model_trained_in():
    loaded = _loaded({"dimension": 2, "sim": "kinematic"})
    with loaded.envs(1) as (env,):
        assert env.job.sim == "physics"
    target_cam_m = loaded.camera.to_camera((loaded.box_lo_m + loaded.box_hi_m) / 2 + [0, 0.01, 0.01])
    (answer,) = predict(loaded, [target_cam_m], sim="physics")
    assert answer["sim"] == "physics"


def test_a_sim_the_batcher_does_not_know_is_refused_not_left_waiting():
    loaded = _loaded({"dimension": 1, "sim": "kinematic"})
    with pytest.raises(ValueError, match="sim 'warp' is none of"):
        loaded.batcher.submit(np.zeros((1, 3)), loaded.camera, sim="warp")


def test_the_array_tiers_are_the_scalar_ones_at_every_threshold():
    thresholds_m = JobSpec().shaping.thresholds_m
    ttd_m = np.array([0.0, *thresholds_m, *(np.array(thresholds_m) + 1e-9), 0.5])
    assert tiers(ttd_m, thresholds_m).tolist() == [tier(float(t), thresholds_m) for t in ttd_m]


@pytest.mark.parametrize(
    ("name", "camera"),
    [
        ("2d-static-noisy", {"noise_mm": 0.5}),
        ("3d-dass", {"noise_mm": 0.5}),
        ("3d-dass", {"noise_mm": 0.05, "depth_noise_mm": 0.6}),  # a camera and markers (issue 31)
    ],
)
def test_both_runners_draw_each_episodes_own_noise_whatever_slot_it_runs_in(name, camera):
    """Issue 23: the environments' runner seeded a slot's first episode only, so the stop rule's
    screen (arrays) and its confirmation (environments) drew the same camera noise for the first
    16 of 300 validation episodes. Now each episode has its seed: 40 noisy episodes are the same
    in 16, 5 or 1 environments, and the same as the array episode."""
    spec = JobSpec.model_validate({**SPECS[name], "camera": camera, "sim": "kinematic"})
    policy = Steering(spec)
    targets = held_out_targets(spec, 40, seed=3)
    seeds = episode_seeds(100, len(targets))
    cameras = [spec.camera.pose()] * len(targets)
    lo, hi = target_box(spec)
    arrays = run_kinematic(
        policy, spec, ActionFunction(spec.shaping, lo, hi, free_axes(lo, hi)), targets, cameras, seeds
    )
    for n_envs in (16, 5, 1):
        envs = run_episodes(policy, spec, targets, seeds, n_envs=n_envs)
        for got, want in zip(envs, arrays, strict=True):
            assert (got["steps"], got["success"]) == (want["steps"], want["success"])
            np.testing.assert_allclose(got["joints_rad"], want["joints_rad"], atol=1e-9)
    assert len({e["final_error_m"] for e in arrays}) > 30  # the noise differs episode to episode


def test_a_camera_with_depth_noise_is_noisy_along_its_line_of_sight():
    """Issue 31, 3: one camera and markers see depth ten times worse than across; a job trains at
    that noise (camera.depth_noise_mm along each seen point's line of sight, noise_mm across)."""
    spec = JobSpec.model_validate({"camera": {"noise_mm": 0.05, "depth_noise_mm": 0.6}, "sim": "kinematic"})
    env = HandEyeEnv(spec)
    env.reset(seed=0)
    p_cam_m = env.camera.to_camera(env.target_m)
    errors = np.array([env.seen_camera_m(env.target_m) - p_cam_m for _ in range(20_000)])
    u = p_cam_m / np.linalg.norm(p_cam_m)
    along = errors @ u
    across = errors - np.outer(along, u)
    assert along.std() * 1e3 == pytest.approx(0.6, rel=0.03)
    assert np.sqrt(np.mean(np.sum(across**2, axis=1)) / 2) * 1e3 == pytest.approx(0.05, rel=0.03)
    assert spec.camera.rms_noise_mm == pytest.approx(np.sqrt((2 * 0.05**2 + 0.6**2) / 3))
