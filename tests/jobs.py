"""Job specs of known cost, as a client posts them (POST /jobs bodies).

The tests submit them (``tests/conftest.py`` re-exports the two jobs), and
``benchmarks/bench_load.py`` drains its burst of ``TINY_JOB`` (and with ``--model 1d`` serves a
``SMALL_JOB`` model): the benchmark measures the same jobs the tests prove work, and a change to
one is a change to both. Plain data with no imports, so a script outside pytest can import it.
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

# One closed-loop step's body for POST /models/{id}/act: a 3-D model's home pose as the default
# camera sees it (tests of the endpoint's guards, not of its answer).
ACT_BODY = {
    "target_cam_m": [-0.11876, -0.121157, 1.732921],
    "tip_cam_m": [-7.7e-05, -0.000382, 1.721627],
    "joints_rad": [-0.0142007, -0.8734833, 1.821274, -2.518587, -1.5707963, -0.0142007],
    "prev_action": None,
}
