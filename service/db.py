"""The database: an engine, sessions, the controller's identity, and the schema's migrations.

The tables are made and migrated by Alembic (service/migrations): `condt db upgrade`, and every
start of the service (`Database.create_all`), upgrade a database to this version's schema,
keeping its sweeps and runs.

Any SQLAlchemy URL works; the default SQLite file runs in WAL mode with a busy timeout, so the
API's reader threads and the scheduler's writes do not block each other.
"""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import create_engine, event, inspect, text
from sqlalchemy.engine import Connection, Engine, make_url
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from service.models import Meta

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


MIGRATIONS = Path(__file__).resolve().with_name("migrations")
# the tables every version made (a database with some of them and no version table is not ours)
TABLES = frozenset({"meta", "sweeps", "runs"})


def alembic_config(connection: Connection | None = None) -> Config:
    """Alembic's configuration for the service's migrations (service/migrations), on
    `connection` when given."""
    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS))
    config.attributes["connection"] = connection
    return config


def head_revision() -> str:
    return ScriptDirectory.from_config(alembic_config()).get_current_head()


def unversioned_revision(connection: Connection) -> str | None:
    """The revision a database the hand-written migrations of earlier versions made is at
    (it has the tables but no alembic_version), told by the columns each revision added or
    dropped; None for an empty database or one Alembic already manages."""
    inspector = inspect(connection)
    tables = set(inspector.get_table_names())
    if "alembic_version" in tables or not tables & TABLES:
        return None
    if not TABLES <= tables:
        raise RuntimeError(
            f"the database has the tables {', '.join(sorted(tables & TABLES))} but not "
            f"{', '.join(sorted(TABLES - tables))}, and no alembic_version: it was not made by this "
            "service; point CONDT_DATABASE_URL at the service's own database or an empty one")
    runs = {c["name"] for c in inspector.get_columns("runs")}
    sweeps = {c["name"] for c in inspector.get_columns("sweeps")}
    if "cancel_requested" in runs:
        return "0001"
    if "search" not in sweeps:
        return "0002"
    if "stop_step" not in runs:
        return "0003"
    if "resources" not in sweeps:
        return "0004"
    return "0005"


@contextmanager
def _file_lock(engine: Engine) -> Iterator[None]:
    """For a SQLite file, an exclusive lock on a file beside it (`filelock`: any OS), held until
    the migration's transaction has committed; nothing for other databases."""
    database = engine.url.database
    if engine.dialect.name != "sqlite" or not database or database == ":memory:":
        yield
        return
    from filelock import FileLock

    with FileLock(f"{Path(database).expanduser()}.migrate-lock"):
        yield


# pg_advisory_xact_lock's key: any constant the service's migrations alone use
MIGRATION_LOCK_KEY = 0x636F6E6474  # "condt"


def upgrade(engine: Engine, revision: str = "head") -> tuple[str | None, str]:
    """Migrate the database to `revision` (default: the newest) in one transaction. A database
    the hand-written migrations of earlier versions made is first stamped with the revision it
    is at. Safe to run from several processes at once: one migrates while the others wait (an
    advisory lock on PostgreSQL, a lock file beside a SQLite file), then find nothing to do.
    Returns (revision before, revision after); before is None for an empty database."""
    with _file_lock(engine), engine.begin() as connection:
        if connection.dialect.name == "postgresql":  # held until this transaction ends
            connection.execute(text("SELECT pg_advisory_xact_lock(:key)"), {"key": MIGRATION_LOCK_KEY})
        before = unversioned_revision(connection)
        config = alembic_config(connection)
        if before is not None:
            command.stamp(config, before)
        else:
            before = MigrationContext.configure(connection).get_current_revision()
        command.upgrade(config, revision)
        after = MigrationContext.configure(connection).get_current_revision()
    return before, after


class Database:
    def __init__(self, url: str) -> None:
        self.url = url
        self.engine = make_engine(url)
        self.sessions = sessionmaker(self.engine, expire_on_commit=False)
        self._instance_id: str | None = None

    def create_all(self) -> tuple[str | None, str]:
        """Make or migrate the tables to this version's (`upgrade`): safe to repeat and to run
        from several processes at once."""
        return upgrade(self.engine)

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


def cmd_upgrade(_args: object = None) -> int:
    """`condt db upgrade`: the configured database (CONDT_DATABASE_URL, default the SQLite file
    under $CONDT_HOME) migrated to this version's tables."""
    from service.core.config import get_settings

    url = get_settings().resolved_database_url()
    engine = make_engine(url)
    try:
        before, after = upgrade(engine)
    finally:
        engine.dispose()
    where = make_url(url).render_as_string(hide_password=True)
    if before == after:
        print(f"{where}: already at revision {after}, the newest")
    else:
        print(f"{where}: upgraded from revision {before or '(empty)'} to {after}")
    return 0
