"""The cell's HTTP client (services/cell/client.py) against the real app (FastAPI's TestClient):
the service's 401, 404 and 422 carried with its message and fields, vectors checked before they are
sent, a refused connection naming the URL; a 429 or 503 retried within its Retry-After and the
client's bound (the app's rate limiter and work limit on a test clock: no real waiting), and a
connection error retried where a second send stores nothing. Over real HTTP:
tests/e2e/test_cell_client.py."""

from __future__ import annotations

from datetime import UTC, datetime
from email.utils import format_datetime
from typing import Any

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient

from api import rate_limits
from api.main import create_app
from services.cell.client import HandEyeClient, Sample, ServiceError
from services.cell.retries import RetryPolicy
from tests.api.calibration_cells import cell_samples, true_camera
from tests.conftest import TINY_JOB, free_port, register_untrained_model
from tests.jobs import ACT_BODY
from tests.services.cell.fake_time import FakeTime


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


# -- retries: 429 and 503 within Retry-After, connection errors where nothing is stored ----------


@pytest.fixture
def rate_limited(settings, monkeypatch):
    """The app with one request every 2 s per client on /act and /predict, its limiter on the
    test's clock, and a registered model."""
    clock = FakeTime()
    monkeypatch.setattr(rate_limits, "time", clock)
    app = create_app(settings.model_copy(update={"predict_rate_per_s": 0.5}))
    with TestClient(app) as c:
        yield c, clock, register_untrained_model(app.state.sessions, TINY_JOB)


def _act(api: HandEyeClient, model_id: str) -> dict:
    body: dict[str, Any] = ACT_BODY
    return api.act(model_id, body["target_cam_m"], body["tip_cam_m"], body["joints_rad"])


def test_a_429_is_retried_after_its_retry_after_and_says_so(rate_limited):
    c, clock, model_id = rate_limited
    notices: list[str] = []
    api = HandEyeClient(http=c, sleep=clock.sleep, wall_clock_s=clock.time, on_retry=notices.append)
    _act(api, model_id)  # the bucket's one token
    assert _act(api, model_id)["joint_goals_rad"]  # refused, waited 2 s as told, then served
    assert clock.slept_s == [2.0]
    assert notices == [f"POST /models/{model_id}/act: service busy (429): retrying in 2 s, attempt 2 of 5"]


def test_a_429_beyond_the_bound_or_past_the_attempts_fails_with_the_services_message(rate_limited):
    c, clock, model_id = rate_limited
    _act(HandEyeClient(http=c), model_id)
    impatient = HandEyeClient(http=c, retry=RetryPolicy(max_wait_s=1.0), sleep=clock.sleep)
    with pytest.raises(ServiceError) as info:
        _act(impatient, model_id)
    assert info.value.status == 429 and clock.slept_s == []
    assert "HANDEYE_PREDICT_RATE_PER_S = 0.5 a second" in str(info.value) and "(retry after 2 s)" in str(
        info.value
    )
    assert str(info.value).endswith("not retried: 2 s more would pass this client's bound of 1 s waited")

    stuck: list[float] = []  # a sleep that passes no time: the limiter refuses every attempt
    api = HandEyeClient(http=c, sleep=stuck.append, on_retry=lambda _: None)
    with pytest.raises(ServiceError, match=r"HTTP 429: .*gave up after 5 attempts and 8 s of waiting$"):
        _act(api, model_id)
    assert stuck == [2.0] * 4
    once = HandEyeClient(http=c, retry=RetryPolicy(attempts=1), sleep=stuck.append)
    with pytest.raises(ServiceError, match=r"\(retry after 2 s\)$"):  # as before retries were made
        _act(once, model_id)
    assert stuck == [2.0] * 4


def test_a_503_is_retried_on_post_calibrations_which_stores_nothing_then(settings):
    """A calculation past HANDEYE_REQUEST_WORK_S is stopped before anything is stored
    (api/bounded.py): retrying POST /calibrations on its 503 cannot store a second record."""
    samples = [
        Sample(np.array(s["tip_cam_m"]), np.array(s["joints_rad"]))
        for s in cell_samples(true_camera(), 7, 30)
    ]
    clock = FakeTime()
    with TestClient(
        create_app(settings.model_copy(update={"request_work_s": 1e-6, "retry_after_s": 3}))
    ) as c:
        api = HandEyeClient(http=c, sleep=clock.sleep, on_retry=lambda _: None)
        with pytest.raises(ServiceError, match="HANDEYE_REQUEST_WORK_S.*gave up after 5 attempts") as info:
            api.calibrate(samples)
        assert info.value.status == 503 and clock.slept_s == [3.0] * 4
        assert c.get("/calibrations").json()["total"] == 0


def _proxy(status: int, headers: dict[str, str], then: int = 200):
    """A proxy in front of the service: ``status`` with ``headers`` first, then ``then``."""
    answers = [status]

    def handle(request: httpx.Request) -> httpx.Response:
        code = answers.pop() if answers else then
        return httpx.Response(
            code, headers=headers if code == status else {}, json={"detail": "upstream busy"}
        )

    return httpx.Client(transport=httpx.MockTransport(handle), base_url="http://proxy")


def test_an_http_date_retry_after_is_waited_and_none_is_not_guessed():
    clock = FakeTime()
    date = format_datetime(datetime.fromtimestamp(clock.time() + 7, UTC), usegmt=True)
    api = HandEyeClient(http=_proxy(503, {"Retry-After": date}), sleep=clock.sleep, wall_clock_s=clock.time,
                        on_retry=lambda _: None)  # fmt: skip
    assert api.model("m") == {"detail": "upstream busy"} and clock.slept_s == [7.0]
    silent = HandEyeClient(http=_proxy(503, {}), sleep=clock.sleep)
    with pytest.raises(ServiceError, match=r"^GET /models/m: HTTP 503: upstream busy$"):
        silent.model("m")
    assert clock.slept_s == [7.0]


class Flaky(TestClient):
    """The app behind a network that fails: ``refused`` connections first (nothing sent), then
    ``lost`` answers (the request handled, its answer lost on the way back)."""

    def __init__(self, app, refused: int = 0, lost: int = 0):
        super().__init__(app)
        self.refused, self.lost = refused, lost

    def request(self, *args, **kwargs):
        if self.refused:
            self.refused -= 1
            raise httpx.ConnectError("[Errno 111] Connection refused")
        response = super().request(*args, **kwargs)
        if self.lost:
            self.lost -= 1
            raise httpx.ReadError("connection reset by peer")
        return response


def test_connection_errors_are_retried_where_a_second_send_stores_nothing(client):
    model_id = register_untrained_model(client.app.state.sessions, TINY_JOB)
    samples = [
        Sample(np.array(s["tip_cam_m"]), np.array(s["joints_rad"]))
        for s in cell_samples(true_camera(), 7, 12)
    ]
    clock = FakeTime()
    notices: list[str] = []

    def api(refused: int = 0, lost: int = 0) -> HandEyeClient:
        """A client the service has answered once: a connection error from then on is a restart."""
        network = Flaky(client.app)
        api = HandEyeClient(http=network, sleep=clock.sleep, on_retry=notices.append)
        api.model(model_id)
        network.refused, network.lost = refused, lost
        return api

    # Never answered: a wrong URL or a service not started, which waiting does not mend.
    with pytest.raises(ServiceError, match="cannot reach the handeye service at http://testserver"):
        HandEyeClient(http=Flaky(client.app, refused=1), sleep=clock.sleep).model(model_id)
    assert clock.slept_s == []
    # An API restarting: connections refused, then served. Nothing was sent, so any call may retry.
    assert api(refused=2).calibrate(samples)["n_samples"] == 12
    assert clock.slept_s == [2.0, 4.0] and notices[0] == (
        "POST /calibrations: service unreachable (ConnectError): retrying in 2 s, attempt 2 of 5"
    )
    # An answer lost after the service handled the request: asked again where that stores nothing.
    assert _act(api(lost=1), model_id)["joint_goals_rad"] and api(lost=1).model(model_id)["id"] == model_id
    assert client.get("/calibrations").json()["total"] == 1
    with pytest.raises(ServiceError, match="not sent again, since the service may have done it") as info:
        api(lost=1).calibrate(samples)
    assert info.value.status is None
    assert client.get("/calibrations").json()["total"] == 2  # stored once, and not again by a retry
    with pytest.raises(ServiceError, match="cannot reach .* gave up after 5 attempts and 30 s of waiting"):
        api(refused=5).model(model_id)


def test_a_retry_policy_refuses_what_is_not_a_bound():
    with pytest.raises(ValueError, match="attempts must be an integer 1-100"):
        RetryPolicy(attempts=0)
    with pytest.raises(ValueError, match="max_wait_s must be a finite number of seconds >= 0"):
        RetryPolicy(max_wait_s=float("inf"))
