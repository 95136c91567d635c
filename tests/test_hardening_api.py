"""Issue 13 ("Hardening"), through the real app (TestClient, a real SQLite registry, the real Redis):

* D6: JSON that Python's parser refuses (an integer of more than 4,300 digits, nesting past the
  recursion limit) is a 422 naming the problem like any invalid JSON, bytes that are not text a 400
  saying so; never FastAPI's bare 400, never a 5xx, never slow.
* D7: stored weights altered after a model was loaded for serving are refused (500, the answer of
  a sha256 mismatch) within HANDEYE_WEIGHTS_RECHECK_S; bytes that hash right but are no policy file
  are refused by /predict, /act and /weights alike.
* HANDEYE_PREDICT_REQUIRES_KEY puts /predict and /act behind the API key, and the OpenAPI says so.
"""

from __future__ import annotations

import gc
import hashlib
import io
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import anyio
import anyio.to_thread
import numpy as np
import pytest
import torch
from fastapi.testclient import TestClient
from sqlalchemy import event, select, update

from api.main import create_app
from services.learning.policy import policy_file_problem
from services.registry.db import make_engine, make_sessionmaker
from services.registry.migrate import upgrade
from services.registry.tables import Model
from services.registry.trained_models import (
    ModelRows,
    WeightsCorrupt,
    WeightsGuard,
    WeightsNotAPolicy,
    get_model,
)
from services.task.camera import CameraPose
from tests.conftest import register_untrained_model
from tests.jobs import ACT_BODY, TINY_JOB
from worker.reaper import Reaper

KEY = "correct horse battery staple"


def _app(settings, **update):
    """A TestClient of the app with these settings changed (untyped: tests reach ``.app.state``)."""
    return TestClient(create_app(settings.model_copy(update=update)))


def target_in_box(client, model_id: str, fraction: float = 0.4) -> str:
    """A target inside the model's box, as the camera sees it (the ``target`` query of /predict)."""
    m = client.get(f"/models/{model_id}").json()
    lo, hi = np.array(m["target_box_base_m"]["lo"]), np.array(m["target_box_base_m"]["hi"])
    camera = CameraPose.from_quaternion(**m["camera_pose_base"])
    return ",".join(map(str, camera.to_camera(lo + fraction * (hi - lo))))


def _stored_weights(client, model_id: str) -> bytes:
    with client.app.state.read_sessions() as session:
        return session.scalar(select(Model.weights).where(Model.id == model_id))


def _store(client, model_id: str, weights: bytes, with_matching_sha: bool = False) -> None:
    values: dict = {"weights": weights}
    if with_matching_sha:
        values |= {"weights_sha256": hashlib.sha256(weights).hexdigest(), "weights_size_bytes": len(weights)}
    with client.app.state.sessions() as session:
        session.execute(update(Model).where(Model.id == model_id).values(**values))
        session.commit()


def _flipped(weights: bytes) -> bytes:
    """The same size, one bit different: what a size check alone would not see."""
    return weights[:-1] + bytes([weights[-1] ^ 1])


def _serving_answers(client, model_id: str, target: str) -> list:
    return [
        client.get("/predict", params={"model_id": model_id, "target": target}),
        client.post(
            "/predict", json={"model_id": model_id, "targets_cam_m": [list(map(float, target.split(",")))]}
        ),
        client.post(f"/models/{model_id}/act", json=ACT_BODY),
    ]


# -- D6: JSON the parser refuses ---------------------------------------------------------------

BIG_INT = '{"seed": ' + "7" * 5000 + "}"
DEEP_LISTS = "[" * 10_000 + "]" * 10_000
DEEP_OBJECTS = '{"a": ' * 10_000 + "1" + "}" * 10_000
BODY_PATHS = ["/jobs", "/predict", "/calibrations", "/models/" + "0" * 32 + "/act"]


@pytest.mark.parametrize("path", BODY_PATHS)
@pytest.mark.parametrize(
    ("body", "words"),
    [
        (BIG_INT, ["integer of 5000 digits", "at most 4300 digits"]),
        ('{"seed": -' + "9" * 1_000_000 + "}", ["integer of 1000000 digits", "at most 4300 digits"]),
        (DEEP_LISTS, ["nests arrays or objects too deeply", "1000 levels"]),
        (DEEP_OBJECTS, ["nests arrays or objects too deeply", "1000 levels"]),
        ("[" * 1_000_000, ["nests arrays or objects too deeply"]),
    ],
    ids=["int-5000-digits", "int-1e6-digits", "10000-nested-lists", "10000-nested-objects", "1e6-open-lists"],
)
def test_json_python_will_not_parse_is_a_422_naming_the_problem(client, path, body, words):
    """Was FastAPI's bare ``400 {"detail": "There was an error parsing the body"}``: the docs
    promise a 422 for a body that is not valid JSON text, and a 400 only for one that is not text."""
    started = time.monotonic()
    r = client.post(path, content=body, headers={"content-type": "application/json"})
    assert time.monotonic() - started < 5  # no hang, even on a megabyte of digits or brackets
    assert r.status_code == 422, r.text
    (error,) = r.json()["detail"]
    assert error["type"] == "json_invalid" and error["field"] == "body" and error["loc"] == ["body"]
    for word in words:
        assert word in error["msg"] and word in r.json()["message"], (word, error["msg"])


@pytest.mark.parametrize("path", BODY_PATHS)
def test_nesting_near_the_parsers_limit_is_always_a_422(client, path):
    """Around the depth where the parser gives up (it depends on the stack at the time), every
    answer is the documented 422, whether the parser or the body's model refuses it."""
    for depth in range(900, 1012, 4):
        for body in ('{"seed": ' + "[" * depth + "]" * depth + "}", "[" * depth + "]" * depth):
            r = client.post(path, content=body, headers={"content-type": "application/json"})
            assert r.status_code == 422, (depth, r.status_code, r.text[:200])


@pytest.mark.parametrize("path", BODY_PATHS)
def test_a_body_that_is_not_text_is_a_400_saying_so(client, path):
    r = client.post(path, content=b'{"seed": "\xff\xfe"}', headers={"content-type": "application/json"})
    assert r.status_code == 400, r.text
    detail = r.json()["detail"]
    assert "could not be decoded as text" in detail and "UTF-8" in detail, detail
    assert "400" in client.get("/openapi.json").json()["paths"]["/jobs"]["post"]["responses"]


# -- D7: weights altered after a model was loaded ----------------------------------------------


@pytest.fixture
def strict(settings):
    """A service that re-checks stored weights on every request (HANDEYE_WEIGHTS_RECHECK_S=0)."""
    with _app(settings, weights_recheck_s=0.0) as c:
        yield c


def test_a_cached_model_whose_weights_are_altered_is_refused(strict):
    """Was: once in the /predict cache, a model answered 200 whatever its stored weights became."""
    model_id = register_untrained_model(strict.app.state.sessions, TINY_JOB)
    target = target_in_box(strict, model_id)
    assert [r.status_code for r in _serving_answers(strict, model_id, target)][:2] == [200, 200]
    good = _stored_weights(strict, model_id)
    _store(strict, model_id, _flipped(good))
    for r in _serving_answers(strict, model_id, target):
        assert r.status_code == 500, r.text
        assert "sha256" in r.json()["detail"] and "refusing" in r.json()["detail"]
    assert strict.get(f"/models/{model_id}/weights").status_code == 500
    _store(strict, model_id, good)  # restored: served again, from the policy still cached
    assert strict.get("/predict", params={"model_id": model_id, "target": target}).status_code == 200


def test_on_postgresql_too(settings, pg_url):
    """The same on PostgreSQL (bytea weights): altered bytes, then bytes with a matching hash."""
    with _app(settings, database_url=pg_url, weights_recheck_s=0.0) as c:
        model_id = register_untrained_model(c.app.state.sessions, TINY_JOB)
        target = target_in_box(c, model_id)
        params = {"model_id": model_id, "target": target}
        assert c.get("/predict", params=params).status_code == 200
        good = _stored_weights(c, model_id)
        _store(c, model_id, _flipped(good))
        r = c.get("/predict", params=params)
        assert r.status_code == 500 and "sha256" in r.json()["detail"], r.text
        _store(c, model_id, b"no policy", with_matching_sha=True)
        for r in (c.get("/predict", params=params), c.get(f"/models/{model_id}/weights")):
            assert r.status_code == 500 and "not a policy file" in r.json()["detail"], r.text


def test_with_a_recheck_window_alterations_are_refused_within_it(settings):
    """The default keeps a request to a dictionary look-up and re-reads the weights at most every
    HANDEYE_WEIGHTS_RECHECK_S: an alteration is refused within that window, and from then on."""
    window_s = 0.5
    with _app(settings, weights_recheck_s=window_s) as c:
        model_id = register_untrained_model(c.app.state.sessions, TINY_JOB)
        target = target_in_box(c, model_id)
        params = {"model_id": model_id, "target": target}
        assert c.get("/predict", params=params).status_code == 200
        _store(c, model_id, _flipped(_stored_weights(c, model_id)))
        altered = time.monotonic()
        while (r := c.get("/predict", params=params)).status_code == 200:
            assert time.monotonic() - altered < window_s + 5, "altered weights still served"
            time.sleep(0.05)
        assert r.status_code == 500 and "refusing" in r.json()["detail"], r.text
        for _ in range(3):  # and it stays refused: no request relies on the older check
            assert c.get("/predict", params=params).status_code == 500


# The app's reaper thread sweeps for dead workers' jobs on its own clock: its queries are no request's.
REAPER_THREAD = Reaper.THREAD_NAME


def test_a_warm_model_is_served_without_reading_the_database_within_the_window(settings):
    """The model's row is read once per window too (ModelRows), so warm answers read nothing; an
    id that is not registered is looked up every time, so a model registered after a 404 is
    found at once."""
    with _app(settings, weights_recheck_s=60.0) as c:
        unknown = "f" * 32
        assert c.get("/predict", params={"model_id": unknown, "target": "0,0,1"}).status_code == 404
        model_id = register_untrained_model(c.app.state.sessions, TINY_JOB)
        params = {"model_id": model_id, "target": target_in_box(c, model_id)}
        first = c.get("/predict", params=params)
        assert first.status_code == 200
        statements: list[str] = []
        engine = c.app.state.engine

        def listener(conn, cursor, statement, *rest) -> None:
            if threading.current_thread().name != REAPER_THREAD:
                statements.append(statement)

        event.listen(engine, "before_cursor_execute", listener)
        try:
            answers = [c.get("/predict", params=params) for _ in range(20)]
        finally:
            event.remove(engine, "before_cursor_execute", listener)
        assert all(r.status_code == 200 and r.json() == first.json() for r in answers)
        assert statements == [], statements


def test_a_stale_row_is_read_again_by_one_request_while_the_others_go_on(settings):
    """When a model's row is due to be read again, one request reads it; those that arrive during
    that read are answered from the row they had, with no query (were: every one of them queried,
    a burst of cold requests every HANDEYE_WEIGHTS_RECHECK_S under load)."""
    with _app(settings) as c:
        model_id = register_untrained_model(c.app.state.sessions, TINY_JOB)
        sessions, engine = c.app.state.read_sessions, c.app.state.engine
        rows = ModelRows(fresh_s=0.05)
        with sessions() as session:
            assert _id(rows.get(session, model_id)) == model_id
        time.sleep(0.1)
        assert rows.fresh(model_id) is None  # stale: the next get reads it again
        reading, release, readers = threading.Event(), threading.Event(), set()

        def hold(*_: Any) -> None:
            if threading.current_thread().name == REAPER_THREAD:
                return
            readers.add(threading.get_ident())
            reading.set()
            release.wait(30)

        def read_again() -> int:
            with sessions() as session:
                rows.get(session, model_id)
            return threading.get_ident()

        event.listen(engine, "before_cursor_execute", hold)
        pool = ThreadPoolExecutor(1)
        try:
            reader = pool.submit(read_again)
            assert reading.wait(30)
            assert _id(rows.fresh(model_id)) == model_id
            with sessions() as session:
                assert _id(rows.get(session, model_id)) == model_id
        finally:
            release.set()
            pool.shutdown()  # the read done before the listener goes
            event.remove(engine, "before_cursor_execute", hold)
        assert readers == {reader.result()}, "only the re-reading request queried"
        assert _id(rows.fresh(model_id)) == model_id


def _id(row: Model | None) -> str | None:
    return None if row is None else row.id


def test_the_running_app_keeps_its_start_up_objects_out_of_full_collections(settings):
    """What the API makes at start-up is frozen (gc.freeze): a full collection then walks only what
    requests made, not torch and every module (~200 ms with the GIL held, /predict's p99)."""
    with _app(settings):
        assert gc.get_freeze_count() > 10_000
    assert gc.get_freeze_count() == 0, "unfrozen when the app stops"


def test_a_warm_answer_takes_no_worker_thread(settings):
    """A warm policy-mode /predict (GET and POST) is answered on the event loop, awaiting its
    batcher round: it is answered while every worker thread is taken, so 50 waiting clients do not
    queue for the 40 threads. A cold one (the first, the model still to load) uses a thread."""
    with _app(settings, weights_recheck_s=60.0) as c:
        model_id = register_untrained_model(c.app.state.sessions, TINY_JOB)
        target = target_in_box(c, model_id)
        params = {"model_id": model_id, "target": target}
        body = {"model_id": model_id, "targets_cam_m": [[float(v) for v in target.split(",")]] * 2}
        first, batch = c.get("/predict", params=params), c.post("/predict", json=body)
        assert first.status_code == batch.status_code == 200
        limiter = c.portal.call(_thread_limiter)
        holder, tokens = object(), limiter.total_tokens
        c.portal.call(_take_all, limiter, holder)
        pool = ThreadPoolExecutor(2)
        try:
            get = pool.submit(c.get, "/predict", params=params)
            post = pool.submit(c.post, "/predict", json=body)
            assert get.result(timeout=30).json() == first.json()
            assert post.result(timeout=30).json() == batch.json()
        finally:  # before the pool is shut down: a request stuck for a thread then finishes
            c.portal.call(_give_back, limiter, holder, tokens)
            pool.shutdown()


async def _thread_limiter() -> anyio.CapacityLimiter:
    return anyio.to_thread.current_default_thread_limiter()


async def _take_all(limiter: anyio.CapacityLimiter, holder: object) -> None:
    limiter.total_tokens = 1
    await limiter.acquire_on_behalf_of(holder)


async def _give_back(limiter: anyio.CapacityLimiter, holder: object, tokens: float) -> None:
    limiter.release_on_behalf_of(holder)
    limiter.total_tokens = tokens


def test_the_default_window_is_one_second(settings):
    assert settings.weights_recheck_s == 1.0


@pytest.mark.parametrize(
    "junk",
    [b"these bytes hash right but are no policy", b"", "torch-file-without-header"],
    ids=["not-torch", "empty", "torch-without-header"],
)
def test_weights_that_hash_right_but_are_no_policy_file_are_refused(client, junk):
    """Was: weights replaced together with a matching weights_sha256 gave /predict a bare 500
    (UnpicklingError, or IndexError) and GET /weights served them with 200. The serving routes
    see the new row within HANDEYE_WEIGHTS_RECHECK_S (the client fixture's: 1 s)."""
    if junk == "torch-file-without-header":
        buffer = io.BytesIO()
        torch.save({"weights": torch.zeros(3)}, buffer)
        junk = buffer.getvalue()
    assert isinstance(junk, bytes)
    model_id = register_untrained_model(client.app.state.sessions, TINY_JOB)
    target = target_in_box(client, model_id)
    assert client.get("/predict", params={"model_id": model_id, "target": target}).status_code == 200
    _store(client, model_id, junk, with_matching_sha=True)
    altered = time.monotonic()
    while client.get("/predict", params={"model_id": model_id, "target": target}).status_code == 200:
        assert time.monotonic() - altered < client.app.state.settings.weights_recheck_s + 5
        time.sleep(0.05)
    answers = [*_serving_answers(client, model_id, target), client.get(f"/models/{model_id}/weights")]
    for r in answers:
        assert r.status_code == 500, (r.request.url, r.text)
        assert r.headers["content-type"] == "application/json"
        detail = r.json()["detail"]
        assert "not a policy file" in detail and "refusing" in detail and model_id in detail, detail
    assert junk not in answers[-1].content or not junk


def test_another_models_policy_under_this_models_row_is_refused(client):
    """Issue 24, 5: a valid policy of another spec (its hash updated with it) was served, and its
    own spec won over the registry row's (a 1-D policy under a 3-D model judged /predict against
    the 1-D box while GET /models said 3-D)."""
    model_id = register_untrained_model(client.app.state.sessions, {**TINY_JOB, "dimension": 3})
    other = register_untrained_model(client.app.state.sessions, TINY_JOB)  # 1-D
    target = target_in_box(client, model_id)
    _store(client, model_id, _stored_weights(client, other), with_matching_sha=True)
    time.sleep(client.app.state.settings.weights_recheck_s + 0.1)  # the serving rows' window
    for r in _serving_answers(client, model_id, target):
        assert r.status_code == 500, r.text
        detail = r.json()["detail"]
        assert "another spec" in detail and "dimension" in detail and model_id in detail, detail
    assert (
        client.get("/predict", params={"model_id": other, "target": target_in_box(client, other)}).status_code
        == 200
    )


def test_a_model_registered_with_bad_weights_is_refused_before_its_first_load(client):
    """The same without a cached policy: the first load is refused with the reason, not a bare 500."""
    model_id = register_untrained_model(client.app.state.sessions, TINY_JOB)
    _store(client, model_id, b"\x80\x02 not a pickle", with_matching_sha=True)
    target = target_in_box(client, model_id)
    for r in _serving_answers(client, model_id, target):
        assert r.status_code == 500 and "not a policy file" in r.json()["detail"], r.text


def test_the_guard_checks_a_policy_file_once_per_sha_and_hashes_every_window(tmp_path):
    """WeightsGuard (services/registry) against a real SQLite registry: the policy-file check runs
    once per (id, sha256), its verdict is remembered; the hash is checked again once the window has
    passed, and at once when the window is 0."""
    engine = make_engine(f"sqlite:///{tmp_path / 'r.sqlite3'}", 30.0)
    upgrade(engine)
    sessions = make_sessionmaker(engine)
    model_id = register_untrained_model(sessions, TINY_JOB)
    checked: list[int] = []

    def check(weights: bytes, registered_spec: dict) -> str | None:
        checked.append(len(weights))
        return policy_file_problem(weights, registered_spec)

    guard, strict_guard = WeightsGuard(60.0, check), WeightsGuard(0.0, check)
    with sessions() as session:
        model = get_model(session, model_id)
        assert model is not None
        assert guard.verified(session, model) is not None  # first: read and checked
        for _ in range(5):
            assert guard.verified(session, model) is None  # within the window: not read
        assert guard.load(session, model) and len(checked) == 1  # a download re-hashes, not re-checks
        for _ in range(3):
            assert strict_guard.verified(session, model) is not None
        assert len(checked) == 2  # one check for each guard, however many reads
        session.execute(update(Model).where(Model.id == model_id).values(weights=b"altered"))
        session.commit()
        with pytest.raises(WeightsCorrupt, match="refusing"):
            strict_guard.verified(session, model)
        assert guard.verified(session, model) is None  # inside its 60 s window it has not looked
        junk = b"not a policy"
        model.weights_sha256 = hashlib.sha256(junk).hexdigest()
        session.execute(update(Model).where(Model.id == model_id).values(weights=junk))
        session.commit()
        for _ in range(3):  # a new sha256 is a new key: checked at once, the verdict remembered
            with pytest.raises(WeightsNotAPolicy, match="not a policy file"):
                guard.verified(session, model)
        assert len(checked) == 3
    engine.dispose()


# -- HANDEYE_PREDICT_REQUIRES_KEY ----------------------------------------------------------------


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
