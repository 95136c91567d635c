"""The robot side of the closed loop: what a cell (a UR10 and a camera) must offer the service's
``POST /models/{id}/act``, a simulated cell that offers it from its own process, an HTTP client of
the API, and ``handeye drive``, the reference loop that joins them.

    protocol.py   Robot and Camera: what an integrator implements for a real cell
    simulated.py  a simulated UR10 and camera in a child process (the hidden truth lives there)
    dry_run.py    a Robot wrapper that prints each goal and never moves
    client.py     the HTTP client: model, act, calibrate, predict_transform; one error type
    drive.py      the loop over targets, the calibration from its samples, the touch test
"""
