"""The environment: frames, episodes, physics against kinematics."""

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from scipy.spatial.transform import Rotation

from services.robot import kinematics
from services.spec import PAPER_TOLERANCE_M, JobSpec
from services.task.camera import CameraPose
from services.task.env import ENV_ID, HandEyeEnv


def test_registered_env_passes_gymnasiums_checker():
    env = gym.make(ENV_ID, spec={"dimension": 2, "sim": "kinematic"})
    check_env(env.unwrapped, skip_render_check=True)
    assert env.action_space.shape == (2,)
    assert env.observation_space.shape == (5,)


@pytest.mark.parametrize(("fields", "steps"), [({}, 16), ({"max_steps": 30}, 30)])
def test_gym_make_takes_spec_fields_as_keywords_and_max_steps_ends_the_episodes(fields, steps):
    env = gym.make(ENV_ID, dimension=2, sim="kinematic", tolerance_m=1e-9, **fields)  # never reached
    inner = env.unwrapped
    assert isinstance(inner, HandEyeEnv)
    assert inner.job.dimension == 2 and inner.job.tolerance_m == 1e-9
    env.reset(seed=0)
    taken, truncated = 0, False
    while not truncated:
        *_, truncated, _ = env.step(env.action_space.sample())
        taken += 1
    assert taken == steps


def test_gymnasium_and_sb3_makers_build_it():
    """gym.make with gymnasium's render_mode (None), and SB3's make_vec_env from the module id."""
    from stable_baselines3.common.env_util import make_vec_env

    assert gym.make(ENV_ID, render_mode=None, dimension=1, sim="kinematic").unwrapped.render_mode is None
    with pytest.raises(ValueError, match=r"renders \['rgb_array'\] or nothing"):
        HandEyeEnv({"dimension": 1, "sim": "kinematic"}, render_mode="ansi")
    venv = make_vec_env(
        "services.task.env:HandEye-v0", n_envs=2, env_kwargs={"dimension": 1, "sim": "kinematic"}
    )
    observations = venv.reset()
    assert isinstance(observations, np.ndarray) and observations.shape == (2, 4)
    venv.close()


def test_keywords_override_a_given_spec():
    env = HandEyeEnv({"dimension": 3, "sim": "kinematic"}, dimension=1)
    assert env.job.dimension == 1 and env.action_space.shape == (1,)


def test_the_previous_action_part_of_the_observation_is_bounded():
    space = HandEyeEnv({"dimension": 3, "sim": "kinematic"}).observation_space
    np.testing.assert_array_equal(space.high[3:], [1.0, 1.0, 1.0])
    np.testing.assert_array_equal(space.low[3:], [-1.0, -1.0, -1.0])
    assert np.all(np.isinf(space.high[:3]))


def test_the_readme_id_makes_the_env_without_an_import():
    """gym.make("module:Id") imports the module that registers the id: the README's one-liner."""
    code = (
        "import gymnasium as gym; "
        "env = gym.make('services.task.env:HandEye-v0', dimension=1, sim='kinematic'); "
        "print(env.action_space.shape)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "(1,)"


@pytest.mark.parametrize("dimension", [1, 2, 3])
def test_targets_fall_in_the_box_and_episodes_start_home(dimension):
    env = HandEyeEnv({"dimension": dimension, "sim": "kinematic"})
    home: np.ndarray | None = None
    for seed in range(20):
        _, info = env.reset(seed=seed)
        assert np.all(info["target_base_m"] >= env.box_lo_m - 1e-12)
        assert np.all(info["target_base_m"] <= env.box_hi_m + 1e-12)
        home = info["tip_base_m"] if home is None else home
        np.testing.assert_allclose(info["tip_base_m"], home, atol=1e-9)
    assert home is not None
    np.testing.assert_allclose(home, (env.box_lo_m + env.box_hi_m) / 2, atol=1e-4)


def test_observation_is_the_error_in_the_camera_frame():
    env = HandEyeEnv({"sim": "kinematic"})
    obs, info = env.reset(seed=3)
    e_base = info["target_base_m"] - info["tip_base_m"]
    scale = env.action_fn.scale_m(float(np.linalg.norm(e_base)))
    np.testing.assert_allclose(obs[:3], env.camera.R_base_cam.T @ e_base / scale, rtol=1e-5)

    # Rotating the camera by Q rotates what it sees by Q's inverse, and nothing else changes.
    Q = Rotation.from_euler("xyz", [25, -40, 70], degrees=True).as_matrix()
    turned = CameraPose(env.camera.position_m, Q @ env.camera.R_base_cam)
    obs_turned, _ = env.reset(seed=3, options={"camera": turned})
    R = env.camera.R_base_cam
    np.testing.assert_allclose(obs_turned[:3], R.T @ Q.T @ R @ obs[:3], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(obs_turned[:3]), np.linalg.norm(obs[:3]), rtol=1e-6)


def test_camera_noise_perturbs_only_the_observation():
    clean = HandEyeEnv({"sim": "kinematic"})
    noisy = HandEyeEnv({"sim": "kinematic", "camera": {"noise_mm": 2.0}})
    o_clean, i_clean = clean.reset(seed=5)
    o_noisy, i_noisy = noisy.reset(seed=5)
    np.testing.assert_allclose(i_clean["target_base_m"], i_noisy["target_base_m"])
    delta_m = (o_noisy[:3] - o_clean[:3]) * clean.action_fn.scale_m(i_clean["ttd_m"])
    assert 0 < np.linalg.norm(delta_m) < 0.02


def test_episode_truncates_after_max_steps_and_success_terminates():
    env = HandEyeEnv({"dimension": 3, "sim": "kinematic"})
    env.reset(seed=0)
    for step in range(1, 17):
        _, _, terminated, truncated, info = env.step(np.zeros(3, np.float32))
        assert not terminated
        assert truncated == (step == 16)
    # Steering straight at the target (knowing the truth) ends the episode with success.
    env.reset(seed=1)
    for _ in range(16):
        e_base = env.target_m - env.tip_m
        a = np.clip(e_base / env.action_fn.scale_m(env.ttd_seen_m), -1, 1)
        _, _, terminated, truncated, info = env.step(a.astype(np.float32))
        if terminated or truncated:
            break
    assert terminated and info["success"] and info["ttd_m"] <= 0.005


def test_physics_settles_where_kinematics_puts_the_tip():
    physics = HandEyeEnv({"sim": "physics"})
    kinematic = HandEyeEnv({"sim": "kinematic"})
    rng = np.random.default_rng(0)
    physics.reset(seed=2)
    kinematic.reset(seed=2)
    for _ in range(8):
        a = rng.uniform(-1, 1, 3).astype(np.float32)
        _, _, _, _, ip = physics.step(a)
        _, _, _, _, ik = kinematic.step(a)
        assert np.linalg.norm(ip["tip_base_m"] - ik["tip_base_m"]) < 5e-5
        p_fk, _ = kinematics.fk(ip["joints_rad"])
        assert np.linalg.norm(p_fk - ip["tip_base_m"]) < 1e-9


def test_spec_defaults_are_the_papers_but_the_tolerance():
    spec = JobSpec()
    assert spec.dimension == 3 and spec.max_steps == 16
    assert spec.tolerance_m == 0.002 and PAPER_TOLERANCE_M == 0.005  # why: the field's comment
    assert spec.shaping.thresholds_m == (0.173, 0.0866, 0.0433)
    assert spec.shaping.reward_gains == (10, 20, 40, 80)
    assert spec.shaping.action_gains_m == (0.1, 0.05, 0.025, 0.0125)
