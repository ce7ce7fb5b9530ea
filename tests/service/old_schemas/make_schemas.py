"""Write the DDL of every landed version of the service's tables, one file per commit and dialect,
from that commit's `service/models.py` (`git show`): the databases the migration tests upgrade.

    .venv/bin/python tests/service/old_schemas/make_schemas.py   # from the repo root, with git history

A commit that changes `service/models.py`'s tables gets a line in COMMITS and a migration in
service/migrations/versions.
"""

from __future__ import annotations

import subprocess
import sys
import types
from pathlib import Path

from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.schema import CreateIndex, CreateTable

HERE = Path(__file__).resolve().parent
# every commit whose models.py changed the tables, oldest first, with its migration's revision
COMMITS = {"75ce841": "0001", "2ffc80d": "0002", "a24b337": "0003", "df188b1": "0004"}
DIALECTS = {"sqlite": sqlite.dialect(), "postgresql": postgresql.dialect()}


def ddl(commit: str, dialect: str) -> str:
    source = subprocess.check_output(["git", "show", f"{commit}:service/models.py"], text=True)
    module = types.ModuleType(f"models_{commit}")
    sys.modules[module.__name__] = module  # the declarative classes resolve their annotations there
    exec(compile(source, f"{commit}:service/models.py", "exec"), module.__dict__)
    lines = [f"-- the service's tables at commit {commit} (migration revision {COMMITS[commit]}), "
             f"{dialect}; made by make_schemas.py"]
    for table in module.Base.metadata.sorted_tables:
        lines.append(str(CreateTable(table).compile(dialect=DIALECTS[dialect])).strip() + ";")
        for index in sorted(table.indexes, key=lambda i: i.name):
            lines.append(str(CreateIndex(index).compile(dialect=DIALECTS[dialect])).strip() + ";")
    return "\n".join(lines) + "\n"


def main() -> None:
    for commit in COMMITS:
        for dialect in DIALECTS:
            (HERE / f"{commit}.{dialect}.sql").write_text(ddl(commit, dialect))


if __name__ == "__main__":
    main()
