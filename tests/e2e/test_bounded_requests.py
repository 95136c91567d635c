"""A request's work ends with its client (issue 35, 1), done for real to uvicorn as a subprocess:
a client that sends a calibration at the sample limit and leaves before the answer stops the
computation (the API says so in its log), and the API goes on answering."""

from __future__ import annotations

import time

import httpx
import numpy as np
import pytest

from tests.services.calibration.test_bounded_work import DEPTH_COV_MM2

pytestmark = pytest.mark.slow


def test_a_client_that_leaves_stops_its_request(make_service):
    service = make_service()
    service.start_api()
    rng = np.random.default_rng(0)
    home = np.array([-0.0142, -0.8735, 1.8213, -2.5186, -1.5708, -0.0142])
    samples = [
        {
            "tip_cam_m": rng.normal([0.0, 0.0, 1.7], 0.1).tolist(),
            "joints_rad": (home + rng.normal(0, 0.1, 6)).tolist(),
            "tip_cov_cam_mm2": DEPTH_COV_MM2.tolist(),
        }
        for _ in range(10_000)
    ]
    with pytest.raises(httpx.ReadTimeout):  # the fit of 10,000 weighted samples takes seconds
        httpx.post(
            f"{service.base_url}/calibrations", json={"samples": samples}, timeout=httpx.Timeout(30, read=0.3)
        )
    deadline = time.monotonic() + 60
    while "client went away; its work was stopped" not in service.logs("api"):
        assert time.monotonic() < deadline, service.tail("api")
        time.sleep(0.2)
    assert httpx.get(f"{service.base_url}/healthz", timeout=10).status_code == 200
    assert httpx.get(f"{service.base_url}/calibrations", timeout=10).json()["total"] == 0
