"""Who gets in and what they can reach: the API key on mutations and downloads, its absence
warned about, downloads that cannot leave the registry, ids that cannot be guessed. TestClient on a
real SQLite file and the real Redis (the running service's logs are checked in
tests/e2e/test_process_faults.py)."""

from __future__ import annotations

import logging
from collections import Counter

import pytest
from fastapi.testclient import TestClient

from api.main import create_app
from tests.conftest import TINY_JOB, free_port, register_untrained_model

KEY = "correct horse battery staple"


@pytest.fixture
def keyed(settings):
    with TestClient(create_app(settings.model_copy(update={"api_key": KEY}))) as c:
        yield c


@pytest.fixture
def model_id(keyed) -> str:
    return register_untrained_model(keyed.app.state.sessions, TINY_JOB)


def guarded(client, model_id: str) -> list[tuple[str, str, dict]]:
    job_id = client.get(f"/models/{model_id}").json()["job_id"]
    return [
        ("post", "/jobs", {"json": TINY_JOB}),
        ("post", f"/jobs/{job_id}/cancel", {}),
        ("get", f"/jobs/{job_id}/recording.mcap", {}),
        ("get", f"/models/{model_id}/weights", {}),
        ("get", f"/models/{model_id}/curve.png", {}),
    ]


def test_mutations_and_downloads_need_the_key(keyed, model_id):
    for method, path, kwargs in guarded(keyed, model_id):
        call = getattr(keyed, method)
        for headers in ({}, {"X-API-Key": ""}):
            r = call(path, headers=headers, **kwargs)
            assert (
                r.status_code == 401
                and "needs the service's API key in the X-API-Key header" in r.json()["detail"]
            )
        for wrong in ("wrong", KEY[:-1], KEY + "!", KEY.upper()):
            r = call(path, headers={"X-API-Key": wrong}, **kwargs)
            assert r.status_code == 401 and "does not match" in r.json()["detail"], (path, wrong)
    assert keyed.get("/jobs").json()["total"] == 1  # no refused POST created a job
    for method, path, kwargs in guarded(keyed, model_id):
        r = getattr(keyed, method)(path, headers={"X-API-Key": KEY}, **kwargs)
        assert r.status_code in (200, 202, 409), (path, r.text)  # 409: cancelling a succeeded job


def test_the_key_is_checked_before_the_body_is_read(settings):
    """Issue 35, 3: without a key, bad UTF-8 was a 400, bad JSON a 422 and 10 MB were parsed before
    their 401. Every keyed operation (HANDEYE_PREDICT_REQUIRES_KEY too) now answers 401 from the
    headers alone, whatever follows them."""
    keyed_settings = settings.model_copy(update={"api_key": KEY, "predict_requires_key": True})
    with TestClient(create_app(keyed_settings)) as c:
        operations = [
            (method.upper(), path.replace("{", "").replace("}", ""))
            for path, ops in c.get("/openapi.json").json()["paths"].items()
            for method, op in ops.items()
            if op.get("security")
        ]
        assert {("POST", "/calibrations/calibration_id/check"), ("POST", "/predict")} <= set(operations)
        bodies = {
            "bad UTF-8": b'{"samples": "\xff\xfe"}',
            "bad JSON": b'{"samples": [',
            "10 MB": b"[" + b"1," * 5_000_000 + b"1]",
        }

        def chunked():  # no Content-Length: the middleware must not wait for the body either
            yield b'{"samples": ['
            raise AssertionError("the body was read")

        for method, path in operations:
            for name, body in {**bodies, "chunked": chunked()}.items():
                r = c.request(method, path, content=body, headers={"content-type": "application/json"})
                assert r.status_code == 401, (method, path, name, r.status_code, r.text[:200])
                assert "X-API-Key" in r.json()["detail"]
        r = c.post("/calibrations", content=bodies["bad JSON"], headers={"X-API-Key": KEY})
        assert r.status_code == 422  # with the key, the body is read and judged as before


def test_reads_and_predict_stay_open(keyed, model_id):
    job_id = keyed.get(f"/models/{model_id}").json()["job_id"]
    for path in ("/jobs", f"/jobs/{job_id}", "/models", f"/models/{model_id}", "/healthz"):
        assert keyed.get(path).status_code == 200, path
    r = keyed.post("/predict", json={"model_id": model_id, "targets_cam_m": [[0, 0, 1]]})
    assert r.status_code in (200, 422), r.text  # answered (422: this point is outside the box)


def test_openapi_declares_the_key(keyed):
    spec = keyed.get("/openapi.json").json()
    (scheme,) = spec["components"]["securitySchemes"].values()
    assert scheme == {**scheme, "type": "apiKey", "in": "header", "name": "X-API-Key"}
    assert "security" in spec["paths"]["/models/{model_id}/weights"]["get"]
    assert "security" not in spec["paths"]["/models/{model_id}"]["get"]


def test_without_a_key_the_openapi_asks_for_none(client):
    """Issue "Hardening", D5: the schema declared X-API-Key (and 401s) that an open service never asks for."""
    spec = client.get("/openapi.json").json()
    assert "securitySchemes" not in spec.get("components", {})
    for path, operations in spec["paths"].items():
        for method, operation in operations.items():
            assert "security" not in operation and "401" not in operation["responses"], (method, path)
    assert client.get("/models/" + "0" * 32 + "/weights").status_code == 404  # open, as the schema says


def test_no_key_means_open_with_a_warning_at_start_up(settings, caplog):
    caplog.set_level(logging.WARNING, logger="handeye.api")
    with TestClient(create_app(settings)) as c:
        assert c.post("/jobs", json=TINY_JOB).status_code == 202
    assert any("HANDEYE_API_KEY is not set" in r.getMessage() for r in caplog.records)


def test_the_key_is_not_in_the_settings_repr_nor_in_any_log_record(settings, caplog):
    caplog.set_level(logging.DEBUG)
    keyed_settings = settings.model_copy(update={"api_key": KEY})
    assert KEY not in repr(keyed_settings) and KEY not in str(keyed_settings)
    with TestClient(create_app(keyed_settings)) as c:
        c.post("/jobs", json=TINY_JOB, headers={"X-API-Key": KEY})
        c.post("/jobs", json=TINY_JOB, headers={"X-API-Key": "not-" + KEY})
    assert caplog.records
    for record in caplog.records:
        assert KEY not in record.getMessage() and KEY not in str(record.__dict__)


def test_a_redis_password_is_in_no_answer_nor_log_line_when_redis_is_down(settings, caplog):
    """Issue "Hardening", D1: the Redis URL's password was printed by /healthz (open to anyone)
    and by POST /jobs's 503 when Redis did not answer."""
    caplog.set_level(logging.DEBUG)
    secret = "redis-secret-pw"
    down = settings.model_copy(update={"redis_url": f"redis://:{secret}@127.0.0.1:{free_port()}/0"})
    with TestClient(create_app(down)) as c:
        health = c.get("/healthz")
        submitted = c.post("/jobs", json=TINY_JOB)
    assert health.status_code == 503 and submitted.status_code == 503
    assert "redis://:***@127.0.0.1" in health.json()["redis"]["detail"]
    assert "redis://:***@127.0.0.1" in submitted.json()["detail"]
    for text in (health.text, submitted.text, *(str(r.__dict__) for r in caplog.records)):
        assert secret not in text


@pytest.mark.parametrize(
    "path",
    [
        "/jobs/..%2F..%2F..%2Fetc%2Fpasswd/recording.mcap",
        "/jobs/%2e%2e/%2e%2e/etc/passwd",
        "/models/..%2F..%2Fetc%2Fpasswd/weights",
        "/models/%2Fetc%2Fpasswd/curve.png",
        "/models/....//....//etc/passwd/weights",
        "/jobs/%00/recording.mcap",
        "/models/" + "a" * 5000 + "/weights",
    ],
)
def test_downloads_cannot_leave_the_registry(client, path):
    """Artifacts are rows looked up by id and a fixed name, never a path on disk: whatever the
    path says, the answer is a 404 (or the router's own 404), never a file."""
    r = client.get(path)
    assert r.status_code == 404, (path, r.status_code)
    assert b"root:" not in r.content


@pytest.mark.parametrize("prefix", ["/calibrations/", "/jobs/", "/models/", "/recipes/"])
def test_an_unknown_id_is_quoted_cut_with_its_length(client, prefix):
    """Issue 35, 6: a 404 echoed the id it was given whole, 10 kB back for 10 kB sent."""
    r = client.get(prefix + "x" * 10_000)
    assert r.status_code == 404, r.text
    detail = r.json()["detail"]
    assert "'" + "x" * 64 + "'... (10,000 characters)" in detail and len(detail) < 250, detail


def test_ids_are_random_128_bit_and_unrelated(client):
    ids = [client.post("/jobs", json={**TINY_JOB, "seed": i}).json()["id"] for i in range(64)]
    assert len(set(ids)) == len(ids)
    assert all(len(i) == 32 and int(i, 16) >= 0 for i in ids)
    # No counter or clock in them: not in creation order, and every position takes many values.
    assert ids != sorted(ids)
    for position in range(32):
        assert len(Counter(i[position] for i in ids)) >= 8, position
