"""Job specs of known cost, as a client posts them (POST /jobs bodies).

The tests submit them (``tests/conftest.py`` re-exports both), and ``benchmarks/bench_load.py``
trains its served model with ``SMALL_JOB`` and drains its burst of ``TINY_JOB``: the benchmark
measures the same jobs the tests prove work, and a change to one is a change to both. Plain data
with no imports, so a script outside pytest can import it.
"""

# A 1-D job the core trains to ~100 % held-out success in 20-60 s on one core (kinematic sim,
# smaller rollouts than the paper's so the budget holds more policy updates).
SMALL_JOB = {
    "dimension": 1,
    "sim": "kinematic",
    "budget": {"max_episodes": 100_000, "max_seconds": 90, "stop_at_success": 0.95},
    "eval_episodes": 100,
    "ppo": {"rollout_steps": 1024},
}

# A job that trains in a few seconds (a worker's first job pays a few more for warm-up): for tests
# of the service's plumbing and the load benchmark's burst, where what is learned does not matter.
TINY_JOB = {
    "dimension": 1,
    "sim": "kinematic",
    "budget": {"max_episodes": 64, "max_seconds": 30, "stop_at_success": None},
    "eval_episodes": 5,
    "ppo": {"n_envs": 2, "rollout_steps": 64, "epochs": 1},
}
