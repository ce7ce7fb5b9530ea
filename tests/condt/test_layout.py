"""The arrows point one way: the core imports no service, worker, dashboard, web or Ray code
(only its command line reaches the service, to serve it and to drive the demo)."""

from __future__ import annotations

import ast
from pathlib import Path

import condt

CORE = Path(condt.__file__).resolve().parent
FORBIDDEN = {"service", "worker", "dashboard", "ray", "fastapi", "starlette", "uvicorn", "sqlalchemy"}


def _imports(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


def test_the_core_imports_nothing_of_the_layers_above_it():
    files = [p for p in CORE.rglob("*.py") if "cli" not in p.relative_to(CORE).parts]
    assert len(files) > 30
    bad = {str(p.relative_to(CORE)): sorted(_imports(p) & FORBIDDEN) for p in files}
    assert {k: v for k, v in bad.items() if v} == {}


def test_the_command_line_reaches_the_service_only_inside_its_commands():
    """`condt --help` stays instant: no module-level import of the service."""
    for path in (CORE / "cli").glob("*.py"):
        top = {node.module.split(".")[0] for node in ast.parse(path.read_text()).body
               if isinstance(node, ast.ImportFrom) and node.module}
        top |= {alias.name.split(".")[0] for node in ast.parse(path.read_text()).body
                if isinstance(node, ast.Import) for alias in node.names}
        assert not top & FORBIDDEN, (path.name, top & FORBIDDEN)
