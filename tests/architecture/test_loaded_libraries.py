"""What a process loads when it imports a layer, checked in a fresh interpreter: the job spec and
the shaping load neither torch nor Stable-Baselines3 (every process reads them), and the API loads
neither the training code nor Stable-Baselines3 (it serves policies; workers train them)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def _fresh(code: str) -> str:
    """What ``code`` prints in a fresh interpreter at the repository's root."""
    run = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    return run.stdout


def _loaded_after(imports: list[str], watched: list[str]) -> list[str]:
    """Which of ``watched`` are in ``sys.modules`` after a fresh interpreter imports ``imports``."""
    out = _fresh(
        "import importlib, json, sys\n"
        f"for name in {imports!r}: importlib.import_module(name)\n"
        f"print(json.dumps([m for m in {watched!r} if m in sys.modules]))\n"
    )
    return json.loads(out.splitlines()[-1])


@pytest.mark.parametrize("module", ["services.spec", "services.task.shaping"])
def test_the_spec_and_the_shaping_load_no_learning_library(module):
    assert _loaded_after([module], ["torch", "stable_baselines3"]) == []


def test_the_api_loads_no_training_code():
    watched = ["stable_baselines3", "services.learning.training", "services.learning.baselines"]
    assert _loaded_after(["api.main"], watched) == []


def test_serving_our_ppo_loads_no_stable_baselines3(tmp_path):
    path = str(tmp_path / "policy.pt")
    out = _fresh(
        "import sys\n"
        "from services.learning.ppo import ActorCritic, PPOPolicy\n"
        "from services.learning.learners import load_policy\n"
        f"PPOPolicy(ActorCritic(4, 1), {{'dimension': 1}}).save({path!r})\n"
        f"print(type(load_policy({path!r})).__name__, 'stable_baselines3' in sys.modules)\n"
    )
    assert out.split() == ["PPOPolicy", "False"]
