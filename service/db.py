"""The database: an engine, sessions, and the controller's identity.

Any SQLAlchemy URL works; the default SQLite file runs in WAL mode with a busy timeout, so the
API's reader threads and the scheduler's writes do not block each other.
"""

from __future__ import annotations

import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from sqlalchemy import create_engine, event, inspect, text
from sqlalchemy.engine import Engine, make_url
from sqlalchemy.exc import DBAPIError, IntegrityError, ProgrammingError
from sqlalchemy.orm import Session, sessionmaker

from service.models import Base, Meta

INSTANCE_KEY = "instance_id"


def make_engine(url: str) -> Engine:
    parsed = make_url(url)
    if parsed.get_backend_name() != "sqlite":
        # routes hold a connection only while their function runs (at most the 40 threads of
        # the threadpool), plus the scheduler's one
        return create_engine(url, pool_pre_ping=True, pool_size=10, max_overflow=40)
    if parsed.database and parsed.database != ":memory:":
        Path(parsed.database).expanduser().parent.mkdir(parents=True, exist_ok=True)
    # SQLite connections are cheap and unbounded: the pool never makes a request wait
    engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": 30},
                           pool_size=40, max_overflow=-1)

    @event.listens_for(engine, "connect")
    def _sqlite_pragmas(dbapi_conn, _record) -> None:
        cur = dbapi_conn.cursor()
        cur.execute("PRAGMA journal_mode=WAL")
        cur.execute("PRAGMA synchronous=NORMAL")
        cur.execute("PRAGMA foreign_keys=ON")
        cur.execute("PRAGMA busy_timeout=30000")
        cur.close()

    return engine


def instance_id(session: Session) -> str:
    """A random id made once per database: it keys this controller's checkpoints, Ray actors and
    MLflow runs, so two databases sharing one $CONDT_HOME or one Ray cluster never mix. Call it
    before adding anything to `session`: making the id commits."""
    row = session.get(Meta, INSTANCE_KEY)
    if row is None:
        session.add(Meta(key=INSTANCE_KEY, value=uuid.uuid4().hex[:12]))
        try:
            session.commit()
        except IntegrityError:  # made concurrently by another process
            session.rollback()
        row = session.get(Meta, INSTANCE_KEY)
    return row.value


# columns earlier versions made and this one does not use: a NOT NULL column without a server
# default would make every insert by this version fail
OBSOLETE_COLUMNS = {"runs": ("cancel_requested",)}


def drop_obsolete_columns(engine: Engine) -> None:
    for table, columns in OBSOLETE_COLUMNS.items():
        present = {c["name"] for c in inspect(engine).get_columns(table)}
        for column in columns:
            if column in present:
                try:
                    with engine.begin() as conn:
                        conn.execute(text(f'ALTER TABLE {table} DROP COLUMN "{column}"'))
                except DBAPIError:  # dropped meanwhile by another process
                    if column in {c["name"] for c in inspect(engine).get_columns(table)}:
                        raise


def add_missing_columns(engine: Engine) -> None:
    """Columns this version added to tables an earlier version made (`create_all` makes only
    missing tables). Every added column is nullable, so `ALTER TABLE ... ADD COLUMN` suffices."""
    inspector = inspect(engine)
    tables = set(inspector.get_table_names())
    for table in Base.metadata.sorted_tables:
        if table.name not in tables:
            continue
        present = {c["name"] for c in inspector.get_columns(table.name)}
        for column in table.columns:
            if column.name in present:
                continue
            assert column.nullable, f"{table.name}.{column.name}: a new column must be nullable"
            ddl = column.type.compile(dialect=engine.dialect)
            try:
                with engine.begin() as conn:
                    conn.execute(text(f'ALTER TABLE {table.name} ADD COLUMN "{column.name}" {ddl}'))
            except DBAPIError:  # added meanwhile by another process
                if column.name not in {c["name"] for c in inspect(engine).get_columns(table.name)}:
                    raise
        for index in table.indexes:
            try:
                index.create(engine, checkfirst=True)
            except DBAPIError:  # made meanwhile by another process
                if index.name not in {i["name"] for i in inspect(engine).get_indexes(table.name)}:
                    raise


class Database:
    def __init__(self, url: str) -> None:
        self.url = url
        self.engine = make_engine(url)
        self.sessions = sessionmaker(self.engine, expire_on_commit=False)
        self._instance_id: str | None = None

    def create_all(self) -> None:
        """Create missing tables and drop columns this version no longer has; safe to repeat
        and to run from several processes at once."""
        for attempt in range(5):
            try:
                Base.metadata.create_all(self.engine)
                break
            except (IntegrityError, ProgrammingError):
                # PostgreSQL: another process created the same table between the check and the
                # CREATE (duplicate pg_type / relation); its tables are there on the next look
                if attempt == 4:
                    raise
                time.sleep(0.2 * (attempt + 1))
        drop_obsolete_columns(self.engine)
        add_missing_columns(self.engine)

    @contextmanager
    def session(self) -> Iterator[Session]:
        with self.sessions() as session:
            yield session

    @property
    def instance_id(self) -> str:
        if self._instance_id is None:
            with self.session() as s:
                self._instance_id = instance_id(s)
        return self._instance_id

    def dispose(self) -> None:
        self.engine.dispose()
