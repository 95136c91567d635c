"""A pin on what the learner does: a tiny job (2-D, physics, two envs, a few rollouts) trained
here gives these weights and metrics. A refactoring must leave it passing; a change that means to
alter learning (defaults, maths, the environment) re-pins it on purpose and says so
(``python tests/services/learning/test_behaviour_pin.py --write`` rewrites the
``behaviour_pin.json`` beside it).

Numbers, not bits. torch's CPU kernels (MKL, oneDNN, ATen's vector paths) pick their code by the
CPU, and an Intel and an AMD machine round the last bits differently, so a hash of the weights
held on one and failed on the other. The pin holds numerically instead:

- counts (episodes, env steps, successes) exactly;
- the metrics to a relative ``TOLERANCE``;
- the weights by a fingerprint: each tensor's RMS and its projections on ``PROJECTIONS`` fixed
  random unit vectors (every weight counts in each), compared in units of the tensor's RMS,
  which is how far a projection moves when every weight moves by its own size.

How wide, in the fingerprint's units: the kernels move it by at most 2.7e-7 (measured here
against the pin with ATen's vector code off, ``ATEN_CPU_CAPABILITY=default``, and 1.6e-7 with
MKL's reproducible mode, ``MKL_CBWR=COMPATIBLE``; an Intel Xeon's median error, 2.7884284810 mm
against this pin's 2.7884299704, is 5e-7 off). One default changed by 1-5 % moves it by 4.2e-2
(``value_coef`` 0.5 -> 0.51) to 1.1e-1 (``learning_rate`` 1e-3 -> 1.01e-3; ``clip_ratio`` 0.2 ->
0.21: 8.9e-2; ``gamma`` 0.9 -> 0.91: 9.2e-2) and the median error by 2-36 %: 1e-4 sits more than
two decades from each. ``test_another_kernel_path_holds_the_pin`` trains on two other kernel
paths of this machine, ``test_a_changed_default_fails_the_pin`` with one default changed.

Re-pinned on purpose three times: moves caught in a servo limit cycle now settle (services/robot/sim.py,
SETTLE_FALLBACK_STEPS), and this run had one; the PPO defaults changed (rollout 1,024, the std
set by the deterministic policy's precision, the learning rate decayed over 150k env steps); the
default tolerance became 2 mm (episodes end nearer the target). Moved from a sha256 to the
fingerprint with the same run's weights (2026-12-19).
"""

from __future__ import annotations

import copy
import json
import os
import subprocess
import sys
import zlib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from services.learning import ppo
from services.learning.training import train

SPEC: dict[str, Any] = {
    "dimension": 2,
    "sim": "physics",
    "seed": 7,
    "budget": {"max_episodes": 96, "max_seconds": 600, "stop_at_success": None},
    "eval_episodes": 20,
    "ppo": {"n_envs": 2, "rollout_steps": 128, "epochs": 2},
}
PIN_FILE = Path(__file__).with_name("behaviour_pin.json")
COUNTS = ("episodes", "env_steps", "success_rate")
METRICS = ("median_error_mm", "mean_return")
TOLERANCE = 1e-4
PROJECTIONS = 8


def fingerprint(state_dict: dict[str, torch.Tensor]) -> dict[str, list[float]]:
    """Per tensor ``[rms, p_1 .. p_PROJECTIONS]``: ``p_k`` is the flattened tensor's projection on
    a fixed random unit vector (seeded by the tensor's name): of the order of the RMS."""
    prints = {}
    for name, tensor in state_dict.items():
        w = tensor.detach().double().numpy().ravel()
        rng = np.random.default_rng(zlib.crc32(name.encode()))
        directions = rng.normal(size=(PROJECTIONS, w.size))
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        rms = float(np.sqrt(np.mean(w**2)))
        prints[name] = [rms, *(directions @ w).tolist()]
    return prints


def pinned_values(spec: dict[str, Any] = SPEC) -> dict[str, Any]:
    torch.set_num_threads(1)
    result = train(spec)
    assert isinstance(result.policy, ppo.PPOPolicy)
    return {
        "weights": fingerprint(result.policy.net.state_dict()),
        **{key: value for key, value in result.metrics.items() if key in COUNTS + METRICS},
    }


def pin_problems(values: dict[str, Any], pin: dict[str, Any]) -> list[str]:
    """Every way ``values`` differ from ``pin`` beyond the tolerance, one line each (empty: held)."""
    problems = [f"{key}: {values[key]} != pinned {pin[key]}" for key in COUNTS if values[key] != pin[key]]
    for key in METRICS:
        if abs(values[key] - pin[key]) > TOLERANCE * abs(pin[key]):
            problems.append(f"{key}: {values[key]!r} vs pinned {pin[key]!r} (relative {TOLERANCE:g})")
    if set(values["weights"]) != set(pin["weights"]):
        return [*problems, f"weights: tensors {sorted(values['weights'])} != pinned {sorted(pin['weights'])}"]
    for name, pinned in pin["weights"].items():
        scale = pinned[0]
        drift = np.max(np.abs(np.subtract(values["weights"][name], pinned))) / scale
        if drift > TOLERANCE:
            problems.append(f"weights {name}: moved {drift:.2e} of its RMS (tolerance {TOLERANCE:g})")
    return problems


def load_pin() -> dict[str, Any]:
    return json.loads(PIN_FILE.read_text())


def test_a_tiny_job_trains_to_the_pinned_weights_and_metrics():
    assert pin_problems(pinned_values(), load_pin()) == []


def test_a_changed_default_fails_the_pin():
    """What the tolerance cannot hide: one PPO default moved by 5 % (the same as editing its line in
    PPOConfig) fails the pin, on the weights and on the metrics."""
    spec = copy.deepcopy(SPEC)
    spec["ppo"]["clip_ratio"] = 0.21  # PPOConfig.clip_ratio = 0.2
    problems = pin_problems(pinned_values(spec), load_pin())
    assert any(p.startswith("weights ") for p in problems), problems
    assert any(p.startswith(METRICS) for p in problems), problems


@pytest.mark.parametrize(
    "kernels", [{"ATEN_CPU_CAPABILITY": "default"}, {"MKL_CBWR": "COMPATIBLE"}], ids=lambda e: str(e)
)
def test_another_kernel_path_holds_the_pin(kernels: dict[str, str]):
    """Other CPUs' rounding, on this one: torch and MKL take their kernel paths from these
    variables at start-up, so a child process trains the pinned job with other bits."""
    root = Path(__file__).resolve().parents[3]
    env = os.environ | kernels | {"PYTHONPATH": str(root)}
    child = subprocess.run(
        [sys.executable, __file__, "--print"], env=env, cwd=root, capture_output=True, text=True, timeout=600
    )
    assert child.returncode == 0, child.stderr[-3000:]
    values = json.loads(child.stdout.strip().splitlines()[-1])
    assert pin_problems(values, load_pin()) == []


if __name__ == "__main__":
    values = pinned_values()
    if "--write" in sys.argv:
        rows = ",\n".join(
            f"  {json.dumps(name)}: {json.dumps(row)}" for name, row in values["weights"].items()
        )
        rest = "".join(f',\n "{key}": {json.dumps(values[key])}' for key in COUNTS + METRICS)
        PIN_FILE.write_text('{\n "weights": {\n' + rows + "\n }" + rest + "\n}\n")
    print(json.dumps(values))
