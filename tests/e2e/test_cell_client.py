"""The cell's HTTP client (services/cell/client.py) over real HTTP, against the API started as a
subprocess (uvicorn): the service's 404s reach the caller with their message. Marked ``slow``."""

from __future__ import annotations

import pytest

from services.cell.client import HandEyeClient, ServiceError
from services.spec import JobSpec
from services.task.env import home_joints_rad

SPEC_3D = JobSpec()
HOME_RAD = home_joints_rad(SPEC_3D)


@pytest.mark.slow
def test_client_over_real_http(make_service):
    service = make_service()
    service.start_api()
    with HandEyeClient(service.base_url) as api:
        with pytest.raises(ServiceError, match="HTTP 404: no model with id 'nope'"):
            api.model("nope")
        with pytest.raises(ServiceError, match="POST /models/nope/act: HTTP 404"):
            api.act("nope", [0, 0, 1.6], [0, 0, 1.7], HOME_RAD)
