"""Apply the Alembic migrations (``services/registry/migrations/``, package data, so an installed
wheel carries them; the repository's top-level ``migrations`` links there): the only way the
schema is made.

The API and every worker call :func:`upgrade` at start-up, so ``docker compose up --scale
worker=4`` starts five processes racing to migrate; a lock (a PostgreSQL advisory lock, or a file
lock beside the SQLite file) lets one migrate while the others wait and then find nothing to do.
"""

from __future__ import annotations

import fcntl
from collections.abc import Iterator
from contextlib import contextmanager
from importlib import resources
from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Connection, Engine, make_url, text

from services.registry.db import is_sqlite

MIGRATIONS_DIR = Path(str(resources.files("services.registry") / "migrations"))
_PG_LOCK_KEY = 0x68616E64  # any constant shared by every process migrating this database


def alembic_config(connection: Connection | None = None) -> Config:
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    if connection is not None:
        cfg.attributes["connection"] = connection
    return cfg


def head_revision() -> str | None:
    return ScriptDirectory.from_config(alembic_config()).get_current_head()


def current_revision(engine: Engine) -> str | None:
    with engine.connect() as connection:
        return MigrationContext.configure(connection).get_current_revision()


def upgrade(engine: Engine, revision: str = "head") -> None:
    url = engine.url.render_as_string(hide_password=False)
    if is_sqlite(url):
        database = make_url(url).database
        if database and database != ":memory:":
            Path(database).parent.mkdir(parents=True, exist_ok=True)
        with _file_lock(Path(f"{database}.migrate.lock")), engine.connect() as connection:
            command.upgrade(alembic_config(connection), revision)
            connection.commit()
        return
    with engine.connect() as connection:
        connection.execute(text("SELECT pg_advisory_lock(:k)"), {"k": _PG_LOCK_KEY})
        connection.commit()
        try:
            command.upgrade(alembic_config(connection), revision)
            connection.commit()
        finally:
            connection.execute(text("SELECT pg_advisory_unlock(:k)"), {"k": _PG_LOCK_KEY})
            connection.commit()


@contextmanager
def _file_lock(path: Path) -> Iterator[None]:
    with open(path, "a+") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)
