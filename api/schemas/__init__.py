"""Request and response bodies, one module per resource (jobs, models, predict, act,
calibrations, health) and what they share (common, covariance)."""
