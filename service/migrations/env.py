"""Alembic's environment for the service's database (`service.db.upgrade` runs it).

The caller passes its open connection (`config.attributes["connection"]`), so the engine's own
settings (SQLite's pragmas, PostgreSQL's pool) apply and the caller decides the transaction.
Without one (the `alembic` command line with `-x url=...`), it connects to that URL or to the
service's configured database.
"""

from __future__ import annotations

from alembic import context
from sqlalchemy.engine import Connection

from service.models import Base

config = context.config


def _migrate(connection: Connection) -> None:
    # SQLite alters most things only by copying the table ("batch" mode)
    context.configure(connection=connection, target_metadata=Base.metadata,
                      render_as_batch=connection.dialect.name == "sqlite", compare_type=True)
    with context.begin_transaction():
        context.run_migrations()


def run() -> None:
    connection = config.attributes.get("connection")
    if connection is not None:
        _migrate(connection)
        return
    from service.db import make_engine

    url = context.get_x_argument(as_dictionary=True).get("url")
    if url is None:
        from service.core.config import get_settings

        url = get_settings().resolved_database_url()
    engine = make_engine(url)
    try:
        with engine.begin() as conn:
            _migrate(conn)
    finally:
        engine.dispose()


if context.is_offline_mode():
    raise SystemExit("the service's migrations run online only: `condt db upgrade`")
run()
