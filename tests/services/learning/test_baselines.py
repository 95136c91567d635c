"""The SB3 peers (SAC, DDPG, SB3 PPO) through the same train(spec), persistence and /predict path."""

import io
from dataclasses import fields

import numpy as np
import pytest

from services.learning.baselines import SB3Policy
from services.learning.configs import DDPGConfig, SACConfig
from services.learning.learners import load_policy
from services.learning.training import train
from services.serving.loaded_model import load_model
from services.serving.predict import predict
from services.spec import JobSpec

PEERS = ("sac", "ddpg", "sb3-ppo")
# Reports every 256 env steps so a tiny episode budget still ends after a few reports.
TINY_SB3 = {
    "sac": {"report_every_steps": 256},
    "ddpg": {"report_every_steps": 256},
    "ppo": {"n_envs": 4, "n_steps": 64, "report_every_steps": 256},
}


def tiny(algorithm: str) -> dict:
    return {
        "algorithm": algorithm,
        "dimension": 1,
        "sim": "kinematic",
        "budget": {"max_episodes": 20, "stop_at_success": None},
        "eval_episodes": 20,
        "sb3": TINY_SB3,
    }


@pytest.fixture(scope="module", params=PEERS)
def trained(request):
    return train(tiny(request.param))


def test_trains_through_train_with_our_metrics_and_curves(trained):
    m, policy = trained.metrics, trained.policy
    assert isinstance(policy, SB3Policy) and policy.algorithm == m["algorithm"]
    assert m["episodes"] >= 20 and m["stopped_by"] == "max_episodes"
    assert m["env_steps"] >= 256 and m["env_steps"] % 256 == 0
    assert m["episodes_evaluated"] == 20 and 0.0 <= m["success_rate"] <= 1.0
    assert m["config"]["report_every_steps"] == 256
    assert len(trained.curve["success_rate"]) == m["episodes"] // 20
    assert JobSpec.model_validate(policy.spec).algorithm == m["algorithm"]


def test_save_then_load_gives_identical_deterministic_actions(trained, tmp_path):
    trained.policy.save(tmp_path / "policy.pt")
    loaded = load_policy(tmp_path / "policy.pt")
    assert type(loaded) is SB3Policy and loaded.algorithm == trained.policy.algorithm
    assert loaded.spec == trained.policy.spec
    obs = np.random.default_rng(0).normal(size=(64, 4)).astype(np.float32)
    batch = loaded.act(obs)
    assert batch.shape == (64, 1) and np.all(np.abs(batch) <= 1.0)
    np.testing.assert_array_equal(trained.policy.act(obs), batch)
    # A single observation: the same action up to float rounding (a batched matmul sums differently).
    np.testing.assert_allclose(loaded.act(obs[0]), batch[0], atol=1e-6)
    np.testing.assert_array_equal(loaded.act(obs), batch)  # deterministic


def test_served_like_ours(trained):
    buffer = io.BytesIO()
    trained.policy.save(buffer)
    loaded = load_model("m1", "sha", buffer.getvalue())
    assert loaded.policy.algorithm == trained.policy.algorithm
    centre_base = (loaded.box_lo_m + loaded.box_hi_m) / 2
    [result] = predict(loaded, [loaded.camera.to_camera(centre_base)])
    assert len(result["joint_goals_rad"]) == 6 and result["steps"] >= 1


def test_same_spec_and_seed_give_the_same_run():
    timing = {"train_seconds", "eval_seconds", "env_steps_per_second"}
    a, b = train(tiny("sb3-ppo")), train(tiny("sb3-ppo"))
    assert {k: v for k, v in a.metrics.items() if k not in timing} == {
        k: v for k, v in b.metrics.items() if k not in timing
    }
    assert a.curve == b.curve


def test_load_policy_reads_our_ppo_too(tmp_path):
    result = train({**tiny("ppo"), "ppo": {"n_envs": 4, "rollout_steps": 256}})
    result.policy.save(tmp_path / "policy.pt")
    loaded = load_policy(tmp_path / "policy.pt")
    assert loaded.algorithm == "ppo"
    obs = np.zeros((3, 4), np.float32)
    np.testing.assert_array_equal(loaded.act(obs), result.policy.act(obs))


def test_spec_takes_peer_overrides_and_refuses_unknown_ones():
    spec = JobSpec.model_validate({"algorithm": "sac", "sb3": {"sac": {"batch_size": 256}}})
    assert spec.sb3.sac.batch_size == 256 and spec.sb3.sac.tau == 2**-8  # Table 1 otherwise
    with pytest.raises(ValueError, match="batch"):
        JobSpec.model_validate({"sb3": {"ddpg": {"batchsize": 8}}})
    with pytest.raises(ValueError):
        JobSpec.model_validate({"algorithm": "td3"})


def test_the_peer_configs_keep_their_field_order():
    # The order is the spec JSON's, stored and saved inside every policy file: SAC and DDPG share
    # base dataclasses, and DDPG's own field must stay where it always was.
    off_policy = ["n_envs", "learning_rate", "buffer_size", "batch_size", "tau", "gamma"]
    updates = ["learning_starts", "train_freq", "gradient_steps", "report_every_steps", "hidden", "layers"]
    assert [f.name for f in fields(SACConfig)] == off_policy + updates
    assert [f.name for f in fields(DDPGConfig)] == off_policy + ["action_noise_std"] + updates
    assert list(JobSpec().model_dump()["sb3"]["ddpg"]) == off_policy + ["action_noise_std"] + updates
