"""The cell's HTTP client (services/cell/client.py) against the real app (FastAPI's TestClient):
the service's 401, 404 and 422 carried with its message and fields, vectors checked before they are
sent, a refused connection naming the URL. Over real HTTP: tests/e2e/test_cell_client.py."""

from __future__ import annotations

import numpy as np
import pytest
from fastapi.testclient import TestClient

from api.main import create_app
from services.cell.client import HandEyeClient, Sample, ServiceError
from tests.conftest import free_port, register_untrained_model


def test_client_404_carries_the_services_message(client):
    api = HandEyeClient(http=client)
    with pytest.raises(ServiceError) as info:
        api.model("no-such-model")
    assert info.value.status == 404
    assert str(info.value) == "GET /models/no-such-model: HTTP 404: no model with id 'no-such-model'"
    with pytest.raises(ServiceError, match=r"HTTP 404: no model with id 'a\?limit=1'"):
        api.model("a?limit=1")  # quoted: an id cannot turn into a query (or another path)


def test_client_422_names_every_field_the_service_refused(client):
    model_id = register_untrained_model(client.app.state.sessions, {"dimension": 2, "sim": "kinematic"})
    api = HandEyeClient(http=client)
    q_home = api.model(model_id)["home_joints_rad"]
    with pytest.raises(ServiceError) as info:
        api.act(model_id, [0.0, 0.0, -1.0], [0.0, 0.0, 1.7], q_home, None, camera_noise_mm=0.0)
    assert info.value.status == 422
    assert [f for f, _ in info.value.fields] == ["target_cam_m"]
    assert str(info.value).startswith(f"POST /models/{model_id}/act: HTTP 422: target_cam_m: ")
    assert "depth" in str(info.value)

    bad_spec = client.post("/jobs", json={"dimension": 4, "tolerance_m": -1})
    error = ServiceError.from_response(bad_spec)
    assert error.status == 422 and {f for f, _ in error.fields} == {"dimension", "tolerance_m"}
    assert "allowed: 1 <= dimension <= 3" in str(error)


def test_client_401_says_how_to_give_the_key(settings):
    keyed = settings.model_copy(update={"api_key": "sesame"})
    with TestClient(create_app(keyed)) as c:
        error = ServiceError.from_response(c.post("/jobs", json={}))
    assert error.status == 401
    assert "X-API-Key" in str(error) and "--api-key or HANDEYE_API_KEY" in str(error)


def test_client_refuses_non_finite_vectors_before_sending(client):
    api = HandEyeClient(http=client)
    with pytest.raises(ValueError, match="tip_cam_m must be finite"):
        api.act("m", [0, 0, 1], [0, float("nan"), 1], [0] * 6)
    with pytest.raises(ValueError, match="joints_rad must have 6 numbers, got 5"):
        api.calibrate([Sample(np.zeros(3), np.zeros(5))])


def test_client_connection_refused_names_the_url():
    url = f"http://127.0.0.1:{free_port()}"
    with HandEyeClient(url, timeout_s=5) as api, pytest.raises(ServiceError) as info:
        api.model("m")
    assert info.value.status is None
    assert f"cannot reach the handeye service at {url}" in str(info.value)
