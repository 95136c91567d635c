"""The ``handeye`` command: train, evaluate, calibrate, drive a cell, serve, run a worker."""
