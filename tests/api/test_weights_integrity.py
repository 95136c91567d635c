"""Stored weights that no longer are what was registered, through the real app (TestClient, a real
SQLite registry, the real Redis; one test on PostgreSQL): weights altered after a model was loaded
for serving are refused (500, the answer of a sha256 mismatch) within HANDEYE_WEIGHTS_RECHECK_S;
bytes that hash right but are no policy file, or another model's policy, are refused by /predict,
/act and /weights alike; WeightsGuard checks a policy file once per sha256 and hashes once per
window (issue 13, D7).
"""

from __future__ import annotations

import hashlib
import io
import time

import pytest
import torch
from sqlalchemy import select, update

from services.learning.policy import policy_file_problem
from services.registry.db import make_engine, make_sessionmaker
from services.registry.migrate import upgrade
from services.registry.tables import Model
from services.registry.trained_models import (
    WeightsCorrupt,
    WeightsGuard,
    WeightsNotAPolicy,
    get_model,
)
from tests.api.helpers import _app, target_in_box
from tests.conftest import register_untrained_model
from tests.jobs import ACT_BODY, TINY_JOB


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
