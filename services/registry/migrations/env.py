"""Alembic environment: run by ``handeye db upgrade``, by the API and workers at start-up
(:mod:`services.registry.migrate`, which hands over a connection) and by the ``alembic`` command
(which reads the URL from the ``HANDEYE_`` settings)."""

from alembic import context

from services.registry.db import make_engine
from services.registry.tables import Base
from services.settings import get_settings

target_metadata = Base.metadata


def run(connection) -> None:
    # Batch mode: SQLite cannot ALTER most things in place, so changes are table copies there.
    context.configure(connection=connection, target_metadata=target_metadata, render_as_batch=True)
    with context.begin_transaction():
        context.run_migrations()


connection = context.config.attributes.get("connection")
if connection is not None:
    run(connection)
else:
    settings = get_settings()
    with make_engine(settings.database_url, settings.sqlite_busy_timeout_s).connect() as conn:
        run(conn)
        conn.commit()
