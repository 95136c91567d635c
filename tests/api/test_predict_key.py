"""HANDEYE_PREDICT_REQUIRES_KEY puts ``/predict`` and ``/act`` behind the API key, and the OpenAPI
says so; by default they stay open. Through the real app (TestClient, a real SQLite registry, the
real Redis).
"""

from __future__ import annotations

from typing import Any

from tests.api.helpers import _app, target_in_box
from tests.conftest import register_untrained_model
from tests.jobs import ACT_BODY, TINY_JOB

KEY = "correct horse battery staple"


def test_predict_and_act_can_require_the_key(settings):
    with _app(settings, api_key=KEY, predict_requires_key=True) as c:
        model_id = register_untrained_model(c.app.state.sessions, TINY_JOB)
        target = target_in_box(c, model_id)
        calls: list[tuple[str, str, dict[str, Any]]] = [
            ("get", "/predict", {"params": {"model_id": model_id, "target": target}}),
            ("post", "/predict", {"json": {"model_id": model_id, "targets_cam_m": [[0.0, 0.0, 1.0]]}}),
            ("post", f"/models/{model_id}/act", {"json": ACT_BODY}),
            ("post", "/predict", {"json": {"not": "a valid body"}}),  # 401 before the body's 422
        ]
        for method, path, kwargs in calls:
            call = getattr(c, method)
            r = call(path, **kwargs)
            assert r.status_code == 401 and "needs the service's API key" in r.json()["detail"], r.text
            r = call(path, headers={"X-API-Key": KEY + "!"}, **kwargs)
            assert r.status_code == 401 and "does not match" in r.json()["detail"], r.text
            r = call(path, headers={"X-API-Key": KEY}, **kwargs)
            assert r.status_code in (200, 422), r.text
        assert c.get("/predict", params=calls[0][2]["params"], headers={"X-API-Key": KEY}).status_code == 200
        for path in ("/models", f"/models/{model_id}", "/jobs", "/healthz"):  # other reads stay open
            assert c.get(path).status_code == 200, path
        spec = c.get("/openapi.json").json()
        for path, method in (("/predict", "get"), ("/predict", "post"), ("/models/{model_id}/act", "post")):
            operation = spec["paths"][path][method]
            assert operation["security"] and "401" in operation["responses"], (method, path)
        assert "security" not in spec["paths"]["/models/{model_id}"]["get"]


def test_by_default_predict_and_act_stay_open_and_the_schema_says_so(settings):
    assert settings.predict_requires_key is False
    with _app(settings, api_key=KEY) as c:
        model_id = register_untrained_model(c.app.state.sessions, TINY_JOB)
        r = c.get("/predict", params={"model_id": model_id, "target": target_in_box(c, model_id)})
        assert r.status_code == 200, r.text
        assert c.post(f"/models/{model_id}/act", json=ACT_BODY).status_code in (200, 422)
        spec = c.get("/openapi.json").json()
        for path, method in (("/predict", "get"), ("/predict", "post"), ("/models/{model_id}/act", "post")):
            operation = spec["paths"][path][method]
            assert "security" not in operation and "401" not in operation["responses"], (method, path)


def test_requiring_the_key_without_a_key_leaves_them_open_with_a_warning(settings, caplog):
    caplog.set_level("WARNING", logger="handeye.api")
    with _app(settings, predict_requires_key=True) as c:
        model_id = register_untrained_model(c.app.state.sessions, TINY_JOB)
        r = c.get("/predict", params={"model_id": model_id, "target": target_in_box(c, model_id)})
        assert r.status_code == 200, r.text
        spec = c.get("/openapi.json").json()
        assert "security" not in spec["paths"]["/predict"]["get"]
    assert any("HANDEYE_PREDICT_REQUIRES_KEY is set without" in rec.getMessage() for rec in caplog.records)
