"""Issue 12: per-client limits of /predict and POST /models/{id}/act (``api/rate_limits.py``).

Through the real app (TestClient on a real SQLite registry and the real Redis; clients told apart by
the address TestClient reports, or by the service's API key): a client over
HANDEYE_PREDICT_RATE_PER_S, or with HANDEYE_PREDICT_CONCURRENCY requests in flight, gets a 429 with
Retry-After naming the limit, while another client is still served; the defaults limit nothing.
The limiter itself is checked from many threads, and for bounded memory.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from fastapi.testclient import TestClient

from api.main import create_app
from api.rate_limits import ClientLimits, Refused
from services.task.camera import CameraPose
from tests.conftest import register_untrained_model
from tests.jobs import ACT_BODY, TINY_JOB

KEY = "correct horse battery staple"


def _targets(client, model_id: str, n: int) -> list[list[float]]:
    """``n`` distinct targets inside the model's box, as the camera sees them."""
    m = client.get(f"/models/{model_id}").json()
    lo, hi = np.array(m["target_box_base_m"]["lo"]), np.array(m["target_box_base_m"]["hi"])
    camera = CameraPose.from_quaternion(**m["camera_pose_base"])
    return [camera.to_camera(lo + f * (hi - lo)).tolist() for f in np.linspace(0.05, 0.95, n)]


def _query(client, model_id: str) -> dict:
    return {"model_id": model_id, "target": ",".join(map(str, _targets(client, model_id, 1)[0]))}


@pytest.fixture
def limited(settings, request):
    """The app with the settings the test's parameter changes, and a registered model."""
    app = create_app(settings.model_copy(update=request.param))
    with TestClient(app) as c:
        yield c, register_untrained_model(app.state.sessions, TINY_JOB)


def _other(client, host: str) -> TestClient:
    """Another client of the same running app, from another address."""
    return TestClient(client.app, client=(host, 50000))


def _assert_429(r, setting: str, value: str) -> int:
    assert r.status_code == 429, r.text
    assert set(r.json()) == {"detail"} and setting in r.json()["detail"] and value in r.json()["detail"]
    retry_after = r.headers["retry-after"]
    assert retry_after.isdigit() and int(retry_after) >= 1, retry_after
    return int(retry_after)


def test_the_defaults_limit_nothing(client):
    """Off by default: no limiter, no 429 in the schema, back-to-back requests all answered."""
    assert client.app.state.settings.predict_rate_per_s is None
    assert client.app.state.settings.predict_concurrency is None
    assert client.app.state.predict_limits is None
    model_id = register_untrained_model(client.app.state.sessions, TINY_JOB)
    params = _query(client, model_id)
    with ThreadPoolExecutor(8) as pool:
        codes = list(pool.map(lambda _: client.get("/predict", params=params).status_code, range(24)))
    assert codes == [200] * 24
    assert [client.post(f"/models/{model_id}/act", json=ACT_BODY).status_code for _ in range(5)] != [429] * 5
    spec = client.get("/openapi.json").json()
    for path, method in (("/predict", "get"), ("/predict", "post"), ("/models/{model_id}/act", "post")):
        assert "429" not in spec["paths"][path][method]["responses"], (method, path)


@pytest.mark.parametrize("limited", [{"predict_rate_per_s": 0.5}], indirect=True)
def test_a_client_over_the_rate_gets_429_while_another_is_served(limited):
    c, model_id = limited
    params = _query(c, model_id)
    a, b = _other(c, "10.0.0.1"), _other(c, "10.0.0.2")
    assert a.get("/predict", params=params).status_code == 200  # the bucket's one token
    wait_s = _assert_429(a.get("/predict", params=params), "HANDEYE_PREDICT_RATE_PER_S", "= 0.5 a second")
    assert wait_s == 2  # a token every 2 s
    assert "address 10.0.0.1" in a.get("/predict", params=params).json()["detail"]
    _assert_429(a.post(f"/models/{model_id}/act", json=ACT_BODY), "HANDEYE_PREDICT_RATE_PER_S", "0.5")
    assert b.get("/predict", params=params).status_code == 200  # another client: its own bucket
    assert b.post(f"/models/{model_id}/act", json=ACT_BODY).status_code == 429  # /act shares it
    assert c.get("/models").status_code == 200 and c.get(f"/models/{model_id}").status_code == 200
    time.sleep(wait_s)
    assert a.get("/predict", params=params).status_code == 200  # served again after Retry-After


@pytest.mark.parametrize("limited", [{"predict_rate_per_s": 0.5, "api_key": KEY}], indirect=True)
def test_the_service_key_is_one_client_and_a_made_up_key_is_none(limited):
    """A client is its X-API-Key only when that is the service's key; a made-up key would let a
    client be new on every request, so it counts as the address the request came from."""
    c, model_id = limited
    params = _query(c, model_id)
    keyed = {"X-API-Key": KEY}
    assert c.get("/predict", params=params, headers=keyed).status_code == 200
    r = c.get("/predict", params=params, headers=keyed)
    _assert_429(r, "HANDEYE_PREDICT_RATE_PER_S", "0.5")
    assert "the service's API key" in r.json()["detail"] and KEY not in r.text
    assert c.get("/predict", params=params).status_code == 200  # the same address without the key
    for made_up in ("a", "b", "c"):
        r = c.get("/predict", params=params, headers={"X-API-Key": made_up})
        _assert_429(r, "HANDEYE_PREDICT_RATE_PER_S", "0.5")
        assert "address testclient" in r.json()["detail"]


def _probe_while_two_run(c, model_id: str) -> dict | None:
    """Two slow POST /predict in flight from one client, and while they run: that client's GET
    /predict and /act, and another client's GET /predict. None if the slow ones ended first."""
    limits = c.app.state.predict_limits
    slow = {"model_id": model_id, "targets_cam_m": _targets(c, model_id, 256)}  # seconds of episodes
    params = _query(c, model_id)
    with ThreadPoolExecutor(2) as pool:
        running = [pool.submit(c.post, "/predict", json=slow) for _ in range(2)]
        deadline = time.monotonic() + 60
        while limits.in_flight("ip:testclient") < 2 and not any(f.done() for f in running):
            assert time.monotonic() < deadline, "the two requests were never in flight together"
            time.sleep(0.002)
        started = time.monotonic()
        probes = {
            "predict": c.get("/predict", params=params),
            "act": c.post(f"/models/{model_id}/act", json=ACT_BODY),
            "seconds": time.monotonic() - started,
        }
        overlapped = not any(f.done() for f in running)
        other = _other(c, "10.0.0.3")  # not limited by the first client's requests in flight
        probes["other_act"] = other.post(f"/models/{model_id}/act", json=ACT_BODY)
        probes["other_predict"] = other.get("/predict", params=params)  # may wait for the round
        probes["slow"] = [f.result(timeout=300) for f in running]
    return probes if overlapped else None


@pytest.mark.parametrize("limited", [{"predict_concurrency": 2}], indirect=True)
def test_the_concurrency_cap_refuses_at_once_and_frees_after(limited):
    c, model_id = limited
    for _ in range(3):  # the slow requests must still run when the probes arrive
        if (probes := _probe_while_two_run(c, model_id)) is not None:
            break
    else:
        pytest.fail("the slow requests always ended before the probes: make them slower")
    refused = probes["predict"]
    assert _assert_429(refused, "HANDEYE_PREDICT_CONCURRENCY", "= 2") == 1
    assert "already has 2 requests in flight" in refused.json()["detail"]
    _assert_429(probes["act"], "HANDEYE_PREDICT_CONCURRENCY", "2")
    assert probes["seconds"] < 2  # refused at once, not queued behind the two
    assert probes["other_act"].status_code in (200, 422), probes["other_act"].text  # served
    assert probes["other_predict"].status_code == 200, probes["other_predict"].text
    assert [r.status_code for r in probes["slow"]] == [200, 200]
    assert c.app.state.predict_limits.in_flight("ip:testclient") == 0  # freed when answered
    assert c.get("/predict", params=_query(c, model_id)).status_code == 200


@pytest.mark.parametrize("limited", [{"predict_rate_per_s": 2, "predict_concurrency": 1}], indirect=True)
def test_the_schema_documents_the_429(limited):
    c, _ = limited
    spec = c.get("/openapi.json").json()
    for path, method in (("/predict", "get"), ("/predict", "post"), ("/models/{model_id}/act", "post")):
        answer = spec["paths"][path][method]["responses"]["429"]
        assert "Retry-After" in answer["headers"], (method, path)
    assert "429" not in spec["paths"]["/models/{model_id}"]["get"]["responses"]


def test_an_answer_that_fails_frees_its_slot(settings):
    """A request that ends in an error (here a 404) is counted out as well as one that succeeds."""
    app = create_app(settings.model_copy(update={"predict_concurrency": 1}))
    with TestClient(app) as c:
        for _ in range(5):
            assert c.get("/predict", params={"model_id": "0" * 32, "target": "0,0,1"}).status_code == 404
        assert app.state.predict_limits.in_flight("ip:testclient") == 0


# -- the limiter itself ------------------------------------------------------------------------


def test_the_limiter_is_exact_under_threads():
    """8 threads hammering 4 clients: no client ever has more than the cap in flight, every
    refusal names it, and all are counted out at the end."""
    cap = 3
    limits = ClientLimits(None, cap)
    lock = threading.Lock()
    now: dict[str, int] = {}
    peak: dict[str, int] = {}
    refused = [0]

    def hammer(worker: int) -> None:
        client = f"c{worker % 4}"
        for _ in range(2000):
            try:
                limits.acquire(client)
            except Refused as exc:
                assert "HANDEYE_PREDICT_CONCURRENCY = 3" in exc.detail and exc.retry_after_s == 1
                with lock:
                    refused[0] += 1
                continue
            with lock:
                now[client] = now.get(client, 0) + 1
                peak[client] = max(peak.get(client, 0), now[client])
            with lock:
                now[client] -= 1
            limits.release(client)

    threads = [threading.Thread(target=hammer, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert max(peak.values()) <= cap
    assert all(limits.in_flight(f"c{i}") == 0 for i in range(4))


def test_the_rate_is_a_token_bucket_of_one_seconds_worth():
    limits = ClientLimits(10, None)
    for _ in range(10):
        limits.acquire("a")  # a burst of one second's worth
    with pytest.raises(Refused, match="HANDEYE_PREDICT_RATE_PER_S = 10 a second") as refused:
        limits.acquire("a")
    assert refused.value.retry_after_s == 1
    limits.acquire("b")  # another client
    time.sleep(0.25)
    limits.acquire("a")  # refilled by two tokens or so
    slow = ClientLimits(0.1, None)
    slow.acquire("a")
    with pytest.raises(Refused) as refused:
        slow.acquire("a")
    assert refused.value.retry_after_s == 10


def test_the_limiter_forgets_idle_clients_and_stays_bounded():
    limits = ClientLimits(1000, 5, max_clients=100)
    for i in range(10_000):
        limits.acquire(f"ip:{i}")
        limits.release(f"ip:{i}")
        assert limits.clients() <= 100
    busy = ClientLimits(None, 2, max_clients=100)
    busy.acquire("holding")  # in flight: never forgotten
    for i in range(1000):
        busy.acquire(f"ip:{i}")
        busy.release(f"ip:{i}")
    assert busy.clients() <= 2 and busy.in_flight("holding") == 1
    idle = ClientLimits(1000, None)
    for i in range(50):
        idle.acquire(f"ip:{i}")
        idle.release(f"ip:{i}")
    assert idle.clients() == 50  # buckets not yet full again: remembered
    time.sleep(1.05)  # a full bucket again (one second's worth): the same as a new client
    for _ in range(4):  # each request forgets up to 16 of them
        idle.acquire("new")
    assert idle.clients() == 1


def test_zero_means_off(settings):
    assert ClientLimits.from_settings(settings) is None
    assert ClientLimits.from_settings(settings.model_copy(update={"predict_rate_per_s": 0.0})) is None
    assert ClientLimits.from_settings(settings.model_copy(update={"predict_concurrency": 0})) is None
    from services.settings import Settings

    assert Settings(predict_rate_per_s="", predict_concurrency="").predict_rate_per_s is None
