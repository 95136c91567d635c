"""The stop rule judges the deterministic policy on validation targets; "achieved" exploration
follows the deterministic policy's precision; moves that do not settle are counted."""

import math

import numpy as np
import pytest

from services.learning import ppo
from services.learning.configs import PPOConfig
from services.learning.training import VALIDATION_EPISODES, ValidationSet, train
from services.recipes import recipe_spec
from services.spec import JobSpec
from services.task.env import HandEyeEnv


@pytest.mark.parametrize(
    ("sim", "tolerance_m"), [("kinematic", 0.005), ("kinematic", 0.001), ("physics", 0.002)]
)
def test_a_1d_job_stops_by_the_stop_rule_and_holds_on_held_out_targets(sim, tolerance_m):
    spec = {
        "dimension": 1,
        "sim": sim,
        "tolerance_m": tolerance_m,
        "eval_episodes": 300,
        "budget": {"max_seconds": 120},
    }
    m = train(spec).metrics
    assert m["stopped_by"] == "stop_at_success" and m["validation"] is not None
    # the kinematic screen passed and the job's own simulator confirmed it on all the targets
    assert m["validation"]["episodes"] == VALIDATION_EPISODES and m["validation"]["sim"] == sim
    assert m["validation"]["success_rate"] >= 0.99 and m["validation"]["median_error_mm"] <= 2.0
    assert m["screens"] >= m["validations"] >= 1 and m["validation_env_steps"] > 0
    assert m["screen_env_steps"] >= m["screens"] * VALIDATION_EPISODES  # every target, every screen
    assert m["success_rate"] >= 0.98  # held-out targets the stop rule never saw
    assert m["median_error_mm"] <= tolerance_m * 1000


def test_the_screen_and_the_confirmation_share_targets_and_each_has_its_placement():
    fixed = JobSpec()
    validation = ValidationSet.of(fixed)
    assert validation.seed not in (fixed.eval_seed, fixed.seed)  # never the held-out evaluation's targets
    assert validation.targets_base_m.shape == (VALIDATION_EPISODES, 3)
    assert len(validation.cameras) == VALIDATION_EPISODES
    pose = fixed.camera.pose()
    assert all(np.array_equal(c.T_base_cam, pose.T_base_cam) for c in validation.cameras)
    randomised = recipe_spec("randomised-camera")
    placements = ValidationSet.of(randomised).cameras
    span = randomised.camera.randomise
    assert span is not None and len({c.position_m.tobytes() for c in placements}) == VALIDATION_EPISODES
    nominal = randomised.camera.pose()
    for camera in placements:
        rotation_deg, offset_m = camera.offset_from(nominal)
        assert np.all(np.abs(rotation_deg) <= span.rotation_deg + 1e-9)
        assert np.all(np.abs(offset_m) <= span.position_m + 1e-12)


def test_without_a_stop_rule_no_validation_runs():
    spec = {"dimension": 1, "sim": "kinematic", "budget": {"max_episodes": 300, "stop_at_success": None}}
    m = train(spec).metrics
    assert m["stopped_by"] == "max_episodes"
    assert m["validations"] == m["screens"] == m["validation_env_steps"] == 0 and m["validation"] is None


def test_achieved_std_is_the_miss_over_the_gain_within_its_bounds():
    cfg = PPOConfig()
    env = HandEyeEnv({"dimension": 3, "sim": "kinematic"})
    gain_m = env.action_fn.scale_m(0.002)  # the nearest DASS tier: 12.5 mm a unit
    std = cfg.exploration_error_ratio * 0.002 / (gain_m * math.sqrt(3))
    assert ppo.achieved_log_std(cfg, 0.002, env) == pytest.approx(math.log(std))
    assert ppo.achieved_log_std(cfg, 0.5, env) == cfg.log_std_init  # far off: the ceiling
    assert ppo.achieved_log_std(cfg, 1e-7, env) == cfg.log_std_final  # spot on: the floor


def test_the_learner_sets_its_std_from_the_deterministic_probe():
    spec = JobSpec.model_validate({"dimension": 2, "sim": "kinematic"})
    envs = [HandEyeEnv(spec) for _ in range(spec.ppo.n_envs)]
    seen: list[dict] = []

    def on_rollout(rollout, live):
        seen.append(rollout.losses)
        return len(seen) < 3 * ppo.PROBE_EVERY_ENV_STEPS // spec.ppo.rollout_steps

    ppo.learn(spec, envs, on_rollout)
    probed = [losses for losses in seen if "probe_median_error_mm" in losses]
    assert len(probed) == 3  # every PROBE_EVERY_ENV_STEPS
    log_std = spec.ppo.log_std_init
    for losses in probed:
        achieved = ppo.achieved_log_std(spec.ppo, losses["probe_median_error_mm"] / 1000, envs[0])
        # Widening at once; narrowing by at most MAX_LOG_STD_NARROWING a probe.
        expected = max(achieved, log_std - ppo.MAX_LOG_STD_NARROWING)
        assert losses["log_std"] == pytest.approx(expected, abs=1e-6)
        log_std = losses["log_std"]
    assert any(losses["log_std"] < spec.ppo.log_std_init for losses in probed)


def test_physics_steps_say_whether_the_move_settled_and_episodes_count_the_ones_that_did_not():
    env = HandEyeEnv({"dimension": 3})
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.zeros(3))
    assert info["settled"] is True and info["unsettled_moves"] == 0
    m = train({"dimension": 1, "budget": {"max_episodes": 40, "stop_at_success": None}}).metrics
    assert m["train_unsettled_moves"] == 0 and m["unsettled_moves"] == 0
