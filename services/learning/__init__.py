"""Learning: our PPO (the paper's learner), the Stable-Baselines3 peers, the policy file, training,
evaluation and the experiment grid."""
