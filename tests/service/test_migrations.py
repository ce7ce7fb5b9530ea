"""The service database's migrations (Alembic, service/migrations): every landed schema, made as
its version made it (tests/service/old_schemas, the DDL of each commit's models) and holding a
sweep and its runs, is upgraded to the newest with every sweep and run kept, to exactly the
tables `service.models` declares; on SQLite here, on PostgreSQL in the slow tier."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from datetime import datetime
from pathlib import Path

import pytest
from sqlalchemy import inspect, text

from service.db import Database, head_revision, unversioned_revision

ROOT = Path(__file__).resolve().parents[2]
SCHEMAS = Path(__file__).resolve().parent / "old_schemas"
sys.path.insert(0, str(SCHEMAS))
from make_schemas import COMMITS  # noqa: E402  (the landed schemas and their revisions)

CREATED = datetime(2026, 12, 12, 7, 30, 0)
RUN_CONFIG = {"variant": "dt", "dataset": "hopper-medium", "seed": 0, "train": {"steps": 40}}


def build(url: str, commit: str) -> Database:
    """A database with the tables as `commit`'s version made them, holding one sweep of two runs
    (one succeeded with its results, one queued), with no alembic_version."""
    db = Database(url)
    ddl = (SCHEMAS / f"{commit}.{db.engine.dialect.name}.sql").read_text()
    revision = COMMITS[commit]
    with db.engine.begin() as conn:
        for statement in ddl.split(";\n"):
            body = "\n".join(line for line in statement.splitlines() if not line.startswith("--"))
            if body.strip():
                conn.execute(text(body))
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
    done = subprocess.run([sys.executable, "-m", "condt.cli", "db", "upgrade"], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert f"from revision 0001 to {head_revision()}" in done.stdout, done.stdout
    db = Database(f"sqlite:///{copy}")
    check_kept(db)
    db.dispose()
    again = subprocess.run([sys.executable, "-m", "condt.cli", "db", "upgrade"], cwd=ROOT, env=env,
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
