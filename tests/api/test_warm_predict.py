"""A warm ``/predict`` (a model already loaded for serving), through the real app (TestClient, a
real SQLite registry, the real Redis): within HANDEYE_WEIGHTS_RECHECK_S it reads nothing from the
database, a stale row is read again by one request while the others go on, the app's start-up
objects are kept out of full garbage collections, and a warm answer takes no worker thread.
"""

from __future__ import annotations

import gc
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import anyio
import anyio.to_thread
from sqlalchemy import event

from services.registry.tables import Model
from services.registry.trained_models import ModelRows
from tests.api.helpers import _app, target_in_box
from tests.conftest import register_untrained_model
from tests.jobs import TINY_JOB
from worker.reaper import Reaper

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
