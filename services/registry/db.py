"""Engines and sessions for the registry database (SQLite by default, PostgreSQL by URL)."""

from __future__ import annotations

from sqlalchemy import Engine, create_engine, event, make_url
from sqlalchemy.orm import Session, sessionmaker


def is_sqlite(url: str) -> bool:
    return make_url(url).get_backend_name() == "sqlite"


def make_engine(url: str, busy_timeout_s: float = 30.0) -> Engine:
    if not is_sqlite(url):
        return create_engine(url, pool_pre_ping=True)
    engine = create_engine(url, connect_args={"timeout": busy_timeout_s, "check_same_thread": False})

    @event.listens_for(engine, "connect")
    def _sqlite_pragmas(dbapi_connection, _record) -> None:
        # Take transaction control from pysqlite so "begin" below decides how a transaction starts.
        dbapi_connection.isolation_level = None
        cursor = dbapi_connection.cursor()
        # WAL: readers never block the writer; several workers write progress at once.
        cursor.execute("PRAGMA journal_mode=WAL")
        cursor.execute(f"PRAGMA busy_timeout={int(busy_timeout_s * 1000)}")
        cursor.execute("PRAGMA foreign_keys=ON")
        cursor.execute("PRAGMA synchronous=NORMAL")
        cursor.close()

    @event.listens_for(engine, "begin")
    def _begin(connection) -> None:
        # A deferred transaction that reads, then writes, fails at once with SQLITE_BUSY when
        # another process wrote in between; taking the write lock up front makes it wait instead.
        # Read-only sessions begin deferred, so readers never queue behind each other.
        connection.exec_driver_sql(
            f"BEGIN {connection.get_execution_options().get('sqlite_begin', 'IMMEDIATE')}"
        )

    return engine


def make_sessionmaker(engine: Engine, read_only: bool = False) -> sessionmaker[Session]:
    """Sessions for ``engine``; ``read_only`` ones must not write (on SQLite they take no lock)."""
    bind = engine.execution_options(sqlite_begin="DEFERRED") if read_only else engine
    return sessionmaker(bind, expire_on_commit=False)


# Query parameters that carry a secret: libpq and redis-py take ``?password=`` (and the like) too.
_SECRET_QUERY_WORDS = ("password", "passwd", "pwd", "secret", "token")


def redacted(url: str) -> str:
    """The URL as it may be shown: its password, and any query parameter holding one, as ***."""
    parsed = make_url(url)
    secret = {k: "***" for k in parsed.query if any(w in k.lower() for w in _SECRET_QUERY_WORDS)}
    shown = parsed.update_query_dict(secret).render_as_string(hide_password=True)
    return shown.replace("=%2A%2A%2A", "=***")  # rendering quotes the query's ***
