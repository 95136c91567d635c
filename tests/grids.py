"""Experiment grids of known cost, as ``POST /experiments`` takes them (``grid_body``) and
``handeye experiment`` runs them: the queued grid's end-to-end test and the API's refusals share
them, as tests/jobs.py holds the jobs."""

from __future__ import annotations

from api.schemas.experiments import grid_body
from services.learning.experiment import Grid

# Two cells of our PPO (no Stable-Baselines3 to import: seconds per process), 20 episodes each.
TINY = Grid(
    algorithms=("ppo",),
    shapings=("static", "dass"),
    dimensions=(1,),
    seeds=(0,),
    max_episodes=20,
    sim="kinematic",
    eval_episodes=10,
    base_spec={"ppo": {"n_envs": 4, "rollout_steps": 256}},
)
TINY_BODY = grid_body(TINY)
