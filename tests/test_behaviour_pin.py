"""A pin on what the learner does: a tiny job (2-D, physics, two envs, a few rollouts) trained
here gives these exact weights and metrics. A refactoring must leave it passing; a change that
means to alter learning (defaults, maths, the environment) re-pins it on purpose and says so.

The figures are this machine's (CPU kernels and library versions may change the last bits), the
machine CI runs on; ``python tests/test_behaviour_pin.py`` prints the values to pin.

Re-pinned on purpose three times: moves caught in a servo limit cycle now settle (services/robot/sim.py,
SETTLE_FALLBACK_STEPS), and this run had one; the PPO defaults changed (rollout 1,024, the std
set by the deterministic policy's precision, the learning rate decayed over 150k env steps); the
default tolerance became 2 mm (episodes end nearer the target).
"""

from __future__ import annotations

import hashlib
import json

import torch

from services.learning import ppo
from services.learning.training import train

SPEC = {
    "dimension": 2,
    "sim": "physics",
    "seed": 7,
    "budget": {"max_episodes": 96, "max_seconds": 600, "stop_at_success": None},
    "eval_episodes": 20,
    "ppo": {"n_envs": 2, "rollout_steps": 128, "epochs": 2},
}
PINNED = {
    "weights_sha256": "68f98eb03da08efb5d89a6b7d1751125ca66bd446aa8650e9806893fb8283c81",
    "episodes": 97,
    "env_steps": 1536,
    "success_rate": 0.45,
    "median_error_mm": 2.788429970408771,
    "mean_return": 5.442367670458551,
}


def pinned_values() -> dict:
    torch.set_num_threads(1)
    result = train(SPEC)
    assert isinstance(result.policy, ppo.Policy)
    digest = hashlib.sha256()
    for name, tensor in result.policy.net.state_dict().items():
        digest.update(name.encode())
        digest.update(tensor.detach().numpy().tobytes())
    return {"weights_sha256": digest.hexdigest()} | {k: result.metrics[k] for k in list(PINNED)[1:]}


def test_a_tiny_job_trains_to_the_pinned_weights_and_metrics():
    assert pinned_values() == PINNED


if __name__ == "__main__":
    print(json.dumps(pinned_values(), indent=1))
