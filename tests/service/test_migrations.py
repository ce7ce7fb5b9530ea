"""The service database's migrations (Alembic, service/migrations): every landed schema, made as
its version made it and holding a sweep and its runs, is upgraded to the newest with every sweep
and run kept, to exactly the tables `service.models` declares; on SQLite here, on PostgreSQL in
the slow tier. The landed schemas are today's tables less what each revision changed since,
checked against each commit's own `service/models.py` where the git history is at hand."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from datetime import datetime
from pathlib import Path

import pytest
from sqlalchemy import Boolean, Column, ForeignKeyConstraint, MetaData, Table, inspect, text
from sqlalchemy.schema import CreateIndex, CreateTable

from service.db import Database, head_revision, unversioned_revision
from service.models import Base

ROOT = Path(__file__).resolve().parents[2]
# every commit that changed the tables, oldest first, and the revision its tables are
COMMITS = {"75ce841": "0001", "2ffc80d": "0002", "a24b337": "0003", "df188b1": "0004"}
# the columns each later revision added: a table at revision r lacks those of revisions after r
ADDED = {"0003": {"sweeps": ("search", "searcher_state", "stopper_state"),
                  "runs": ("config_index", "params", "stop_reason")},
         "0004": {"runs": ("stop_step",)},
         "0005": {"sweeps": ("resources",)},
         "0006": {"runs": ("origin",)}}
# the tables each later revision made: a database at revision r has none of those of revisions after r
MADE = {"0006": ("bundles", "bundle_sweeps", "bundle_metrics")}
CREATED = datetime(2026, 12, 12, 7, 30, 0)
RUN_CONFIG = {"variant": "dt", "dataset": "hopper-medium", "seed": 0, "train": {"steps": 40}}


def landed_tables(revision: str) -> MetaData:
    """The tables as the version at `revision` made them: today's, less the tables and columns
    later revisions added, plus runs.cancel_requested (NOT NULL, no default) that 0002 dropped."""
    later = {(t, c) for r, tables in ADDED.items() if r > revision for t, cs in tables.items() for c in cs}
    newer = {t for r, tables in MADE.items() if r > revision for t in tables}
    metadata = MetaData()
    for table in Base.metadata.sorted_tables:
        if table.name in newer:
            continue
        # Column._copy: what Table.to_metadata copies columns with (Column.copy is deprecated)
        columns = [c._copy() for c in table.columns if (table.name, c.name) not in later]
        if table.name == "runs" and revision == "0001":
            at = [c.name for c in columns].index("worker") + 1
            columns.insert(at, Column("cancel_requested", Boolean, nullable=False))
        keys = [ForeignKeyConstraint([fk.parent.name], [fk.target_fullname]) for fk in table.foreign_keys]
        Table(table.name, metadata, *columns, *keys)
    return metadata


def ddl(metadata: MetaData, dialect) -> list[str]:
    out = []
    for table in metadata.sorted_tables:
        out.append(str(CreateTable(table).compile(dialect=dialect)).strip())
        indexes = sorted(table.indexes, key=lambda i: i.name)
        out += [str(CreateIndex(i).compile(dialect=dialect)) for i in indexes]
    return out


@pytest.mark.parametrize("commit", list(COMMITS))
def test_the_landed_tables_are_those_each_commits_models_made(commit):
    """The schemas these tests upgrade are the ones each version's `create_all` made (its
    models.py from git), in both dialects."""
    import types

    from sqlalchemy.dialects import postgresql, sqlite

    shown = subprocess.run(["git", "show", f"{commit}:service/models.py"], cwd=ROOT,
                           capture_output=True, text=True)
    if shown.returncode != 0:
        pytest.skip(f"no git history with commit {commit} here (a shallow clone or an sdist)")
    module = types.ModuleType(f"models_{commit}")
    sys.modules[module.__name__] = module  # the declarative classes resolve their annotations there
    try:
        exec(compile(shown.stdout, f"{commit}:service/models.py", "exec"), module.__dict__)
        for dialect in (sqlite.dialect(), postgresql.dialect()):
            assert ddl(module.Base.metadata, dialect) == ddl(landed_tables(COMMITS[commit]), dialect)
    finally:
        del sys.modules[module.__name__]


def build(url: str, commit: str) -> Database:
    """A database with the tables as `commit`'s version made them, holding one sweep of two runs
    (one succeeded with its results, one queued), with no alembic_version."""
    db = Database(url)
    revision = COMMITS[commit]
    landed_tables(revision).create_all(db.engine)
    with db.engine.begin() as conn:
        sweep = {"name": "old sweep", "created_at": CREATED, "fidelity": "paper",
                 "variants": json.dumps(["dt", "condt"]), "datasets": json.dumps(["hopper-medium"]),
                 "seeds": json.dumps([0]), "config": json.dumps({"train": {"steps": 40}})}
        if revision >= "0003":
            sweep["search"] = json.dumps({"algorithm": "grid", "space": {}})
        insert(conn, "sweeps", sweep)
        conn.execute(text("INSERT INTO meta (key, value) VALUES ('instance_id', 'abcdef012345')"))
        for variant, status in (("dt", "succeeded"), ("condt", "queued")):
            run = {"sweep_id": 1, "variant": variant, "dataset": "hopper-medium", "seed": 0,
                   "status": status, "config": json.dumps({**RUN_CONFIG, "variant": variant}),
                   "resolved_config": json.dumps({**RUN_CONFIG, "variant": variant}),
                   "step": 40 if status == "succeeded" else 0, "total_steps": 40,
                   "latest_metrics": json.dumps({"train/loss": 0.5}), "checkpoint_dir": f"/ckpt/{variant}",
                   "mlflow_run_id": f"mlflow-{variant}", "attempts": 1, "failures": 0,
                   "eval_history": json.dumps([[40, 12.5]]) if status == "succeeded" else None,
                   "total_seconds": 3.25 if status == "succeeded" else None,
                   "created_at": CREATED, "version": 3}
            if revision == "0001":
                run["cancel_requested"] = False
            if revision >= "0003":
                run.update(config_index=0, params=json.dumps({"train.lr": 1e-4}), stop_reason=None)
            if revision >= "0004":
                run["stop_step"] = None
            insert(conn, "runs", run)
    return db


def insert(conn, table: str, row: dict) -> None:
    columns = ", ".join(f'"{k}"' for k in row)
    conn.execute(text(f"INSERT INTO {table} ({columns}) VALUES ({', '.join(':' + k for k in row)})"), row)


def schema_differences(db: Database) -> list:
    """What Alembic's autogenerate would change to make the tables `service.models`'s."""
    from alembic.autogenerate import compare_metadata
    from alembic.runtime.migration import MigrationContext

    from service.models import Base

    with db.engine.connect() as conn:
        return compare_metadata(MigrationContext.configure(conn, opts={"compare_type": True}), Base.metadata)


def check_kept(db: Database) -> None:
    """The sweep and both runs are there with their values, readable through the service's
    models, and the service can add to them."""
    from service.models import Run, Sweep
    from service.sweeps import get_sweep, list_sweeps

    with db.session() as s:
        [row] = list_sweeps(s)
        assert row["name"] == "old sweep" and row["counts"]["succeeded"] == 1, row
        sweep = get_sweep(s, 1)
        assert [(r["variant"], r["status"], r["step"]) for r in sweep["runs"]] == [
            ("dt", "succeeded", 40), ("condt", "queued", 0)]
        done = s.get(Run, 1)
        assert done.eval_history == [[40, 12.5]] and done.total_seconds == 3.25
        assert done.mlflow_run_id == "mlflow-dt" and done.checkpoint_dir == "/ckpt/dt"
        assert done.run_config.train.steps == 40 and done.created_at == CREATED
        assert s.get(Sweep, 1).resources is None
        s.add(Run(sweep_id=1, variant="dt", dataset="hopper-medium", seed=1, config=RUN_CONFIG,
                  checkpoint_dir="/ckpt/new", latest_metrics={}))
        s.commit()
    assert db.instance_id == "abcdef012345"


def test_a_new_database_gets_the_newest_tables_from_the_migrations(tmp_path):
    db = Database(f"sqlite:///{tmp_path / 'new.db'}")
    assert db.create_all() == (None, head_revision())
    assert db.create_all() == (head_revision(), head_revision())  # and again: nothing to do
    assert schema_differences(db) == []
    db.dispose()


@pytest.mark.parametrize("commit", list(COMMITS))
def test_every_landed_sqlite_schema_is_upgraded_with_its_sweeps_and_runs_kept(tmp_path, commit):
    url = f"sqlite:///{tmp_path / 'service.db'}"
    old = build(url, commit)
    with old.engine.connect() as conn:  # told from its columns: no alembic_version yet
        assert unversioned_revision(conn) == COMMITS[commit]
    old.dispose()
    db = Database(url)
    assert db.create_all() == (COMMITS[commit], head_revision())
    assert schema_differences(db) == []
    check_kept(db)
    db.dispose()


def test_condt_db_upgrade_on_a_copy_of_an_older_database_keeps_every_sweep_and_run(tmp_path):
    original = tmp_path / "older.db"
    build(f"sqlite:///{original}", "75ce841").dispose()
    copy = tmp_path / "copy.db"
    shutil.copy(original, copy)
    env = {**os.environ, "CONDT_DATABASE_URL": f"sqlite:///{copy}"}
    done = subprocess.run([sys.executable, "-m", "lab", "db", "upgrade"], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert f"from revision 0001 to {head_revision()}" in done.stdout, done.stdout
    db = Database(f"sqlite:///{copy}")
    check_kept(db)
    db.dispose()
    again = subprocess.run([sys.executable, "-m", "lab", "db", "upgrade"], cwd=ROOT, env=env,
                           capture_output=True, text=True, timeout=120)
    assert again.returncode == 0 and "already at" in again.stdout, (again.stdout, again.stderr[-2000:])
    with Database(f"sqlite:///{original}").engine.connect() as conn:  # the original is untouched
        assert "alembic_version" not in inspect(conn).get_table_names()


def test_several_processes_upgrading_one_sqlite_database_at_once_all_succeed(tmp_path):
    url = f"sqlite:///{tmp_path / 'service.db'}"
    build(url, "75ce841").dispose()
    code = f"from service.db import Database; print(Database({url!r}).create_all())"
    procs = [subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(3)]
    outs = [p.communicate(timeout=120) for p in procs]
    assert all(p.returncode == 0 for p in procs), [err[-800:] for _, err in outs]
    head = head_revision()
    assert sorted(out.strip() for out, _ in outs) == [f"('0001', '{head}')"] + [f"('{head}', '{head}')"] * 2
    db = Database(url)
    check_kept(db)
    db.dispose()


def test_a_database_with_foreign_tables_is_refused_with_the_reason(tmp_path):
    db = Database(f"sqlite:///{tmp_path / 'other.db'}")
    with db.engine.begin() as conn:
        conn.execute(text("CREATE TABLE runs (id INTEGER PRIMARY KEY)"))
    with pytest.raises(RuntimeError, match="has the tables runs but not meta, sweeps"):
        db.create_all()
    db.dispose()


@pytest.mark.slow(reason="starts a PostgreSQL server")
@pytest.mark.parametrize("commit", list(COMMITS))
def test_every_landed_postgres_schema_is_upgraded_with_its_sweeps_and_runs_kept(postgres_server, commit):
    url = postgres_server(f"condt_migrate_{commit}")
    build(url, commit).dispose()
    db = Database(url)
    assert db.create_all() == (COMMITS[commit], head_revision())
    assert schema_differences(db) == []
    check_kept(db)
    db.dispose()


def test_an_installed_package_has_every_migration_file():
    """pyproject's package data names every file under service/migrations (Alembic reads them
    as files at run time)."""
    import fnmatch

    tomllib = pytest.importorskip("tomllib")  # Python 3.11+
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    globs = pyproject["tool"]["setuptools"]["package-data"]["service"]
    files = [p.relative_to(ROOT / "service").as_posix()
             for p in (ROOT / "service" / "migrations").rglob("*")
             if p.is_file() and "__pycache__" not in p.parts]
    assert files and all(any(fnmatch.fnmatch(f, g) for g in globs) for f in files), (files, globs)
