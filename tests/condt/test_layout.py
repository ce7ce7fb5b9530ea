"""The arrows point one way: lab → dashboard → service → worker → condt. The core imports no
service, worker, dashboard, web or Ray code; the service no dashboard; the worker no service; only
the top floor (`lab`) composes them. And no two modules import each other, however indirectly."""

from __future__ import annotations

import ast
from pathlib import Path

import condt

ROOT = Path(condt.__file__).resolve().parents[1]
PACKAGES = ("condt", "worker", "service", "dashboard", "lab")
WEB_AND_RAY = {"ray", "fastapi", "starlette", "uvicorn", "sqlalchemy"}
# what each layer must not import: the layers above it (and, for the core, web and Ray code)
FORBIDDEN = {
    "condt": {"service", "worker", "dashboard", "lab"} | WEB_AND_RAY,
    "worker": {"service", "dashboard", "lab"},
    "service": {"dashboard", "lab"},
    "dashboard": {"lab"},
}


def _modules() -> dict[str, Path]:
    out = {}
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


def _imports(path: Path, *, module_level: bool = False, modules: dict[str, Path] | None = None) -> set[str]:
    """Every module `path` imports (function-level ones too, unless `module_level`), as written;
    ``if TYPE_CHECKING:`` blocks are left out (they never run). With `modules`, ``from a import
    b`` names ``a.b`` alone where that is one of them (``a``, its package, is initialised first
    in any case), else ``a``."""
    nodes: list[ast.Import | ast.ImportFrom] = []

    def visit(parent: ast.AST) -> None:
        for node in ast.iter_child_nodes(parent):
            if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
                continue
            if module_level and isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                continue
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                nodes.append(node)
            visit(node)

    visit(ast.parse(path.read_text()))
    names = set()
    for node in nodes:
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif node.module and node.level == 0:
            for alias in node.names:
                sub = f"{node.module}.{alias.name}"
                names |= {sub} if modules is not None and sub in modules else {node.module}
    return names


def test_every_layer_imports_only_the_layers_below_it():
    modules = _modules()
    assert len([m for m in modules if m.startswith("condt.")]) > 30
    bad = {}
    for name, path in modules.items():
        forbidden = FORBIDDEN.get(name.split(".")[0], set())
        found = sorted({i.split(".")[0] for i in _imports(path)} & forbidden)
        if found:
            bad[name] = found
    assert bad == {}


def test_the_core_command_line_stays_instant():
    """`condt --help`: no module-level import of torch, MLflow or the layers above."""
    for path in (ROOT / "condt" / "cli").glob("*.py"):
        top = {i.split(".")[0] for i in _imports(path, module_level=True)}
        assert not top & ({"torch", "mlflow"} | FORBIDDEN["condt"]), (path.name, top)


def _import_graph(*, module_level: bool = False) -> dict[str, set[str]]:
    """module -> the project modules it imports (inside functions too, unless `module_level`:
    an import moved into a function hides a loop, it does not remove it)."""
    modules = _modules()
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        graph[name] = {i for i in _imports(path, module_level=module_level, modules=modules)
                       if i in modules and i != name}
    return graph


def _loops(graph: dict[str, set[str]]) -> list[frozenset[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[frozenset[str]] = []

    def strongconnect(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                strongconnect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.add(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(frozenset(component))

    for v in sorted(graph):
        if v not in index:
            strongconnect(v)
    return out


def test_the_loop_finder_finds_a_loop():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert _loops(graph) == [frozenset({"a", "b", "c"})]
    assert _loops({"a": {"b"}, "b": set()}) == []


def test_no_import_loop_among_the_projects_modules():
    graph = _import_graph()
    assert {"condt.tables", "condt.records", "service.results", "lab.app"} <= set(graph)
    assert "condt.records" in graph["service.results"]  # the graph sees `from a import b`
    assert "lab.server" in graph["lab.demo"]  # ... and imports inside functions
    assert "lab.server" not in _import_graph(module_level=True)["lab.demo"]
    assert set(_loops(graph)) == set(), "import loops"
