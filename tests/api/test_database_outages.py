"""PostgreSQL out at the worst moment of an API request, for real (the server terminates the
connection): after the request's last read, when only the session's closing rollback is left
(issue 24, 8), the answer is sent and the lost connection is a warning, not a traceback. A worker
registering through an outage: tests/worker/test_registration_outages.py."""

from __future__ import annotations

import logging

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, event, text

from api.main import create_app
from tests.conftest import PG_ADMIN_URL, settings_of


@pytest.fixture
def pg_client(pg_url, tmp_path, queue_name):
    app = create_app(settings_of(tmp_path, pg_url, queue_name))
    with TestClient(app) as client:  # server exceptions are raised here: a traceback fails the test
        yield app, client


def test_a_connection_cut_after_the_last_read_is_a_warning_not_a_traceback(pg_client, caplog):
    app, client = pg_client
    admin = create_engine(PG_ADMIN_URL, isolation_level="AUTOCOMMIT")
    armed = {"cut": False}

    @event.listens_for(app.state.engine, "after_cursor_execute")
    def cut_after_the_page_read(connection, _cursor, statement, *_args) -> None:
        # GET /models reads a count, then the page (ORDER BY): cut the connection after the page.
        if armed["cut"] and "FROM models" in statement and "ORDER BY" in statement:
            armed["cut"] = False
            pid = connection.exec_driver_sql("SELECT pg_backend_pid()").scalar()
            with admin.connect() as c:
                c.execute(text("SELECT pg_terminate_backend(:pid)"), {"pid": pid})

    caplog.set_level(logging.WARNING)
    for _ in range(5):
        armed["cut"] = True
        r = client.get("/models")
        assert r.status_code == 200 and r.json()["total"] == 0, r.text
        assert not armed["cut"]  # the cut happened
    admin.dispose()
    assert client.get("/healthz").json()["database"]["ok"]  # the pool left the dead connections
    lost = [r for r in caplog.records if "connection lost after the answer" in r.getMessage()]
    assert len(lost) == 5 and all(r.levelno == logging.WARNING and not r.exc_info for r in lost)
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]
