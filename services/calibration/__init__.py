"""Calibration: the rigid fit and its uncertainty, the policy's own calibration, the classical solvers,
exports."""
