"""Every MLflow metric, tag and artifact name is spelled once, in `condt.mlflow_names`: the
project's sources (condt, worker, service, dashboard, lab: Python, the dashboard's templates and
script) write none of them as a literal.

Three checks, on each Python file's syntax tree (its docstrings and other bare strings are prose
and left out):

* a string literal that is one of the module's names with a ``/`` or ``.`` in it
  (``loss/dt``, ``condt.run_key``, ``embeddings.json``), or starts a family's prefix (``eval/``,
  ``runtime.``: ``f"runtime.{k}"`` too), wherever it stands;
* the name argument of MLflow's writers and readers (``set_tag``, ``log_metric``,
  ``log_artifact``, ``get_metric_history``, ``download_artifacts``, ``RunTag``, ``Metric``, ...)
  and of the project's own history readers is never a literal: this catches the plain-word
  names too (``variant``, ``lr``, ``checkpoint``), which as values alone would match every
  dictionary key of that spelling;
* a ``tags={...}`` argument has no literal key.

The templates' Jinja expressions and the dashboard's script get the first check on their quoted
strings (their prose may name a metric: it documents, it does not read). The checks prove
themselves on a planted snippet first.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

import condt
from condt import mlflow_names as names

ROOT = Path(condt.__file__).resolve().parents[1]
PACKAGES = ("condt", "worker", "service", "dashboard", "lab")
NAMES_FILE = Path(names.__file__).resolve()

# call -> the positions of its name argument (MLflow's client takes the run id first, its fluent
# API the name first: both are checked where they differ); any of KEYWORDS counts too
NAME_ARGUMENTS: dict[str, tuple[int, ...]] = {
    "set_tag": (0, 1), "delete_tag": (0, 1), "log_metric": (0, 1), "log_param": (0, 1),
    "set_experiment_tag": (1,), "get_metric_history": (1,), "download_artifacts": (1,),
    "list_artifacts": (1,), "log_artifact": (1, 2), "log_artifacts": (1, 2), "log_dict": (1, 2),
    "log_text": (1, 2), "create_logged_model": (), "log_model": (),
    "Metric": (0,), "RunTag": (0,), "InputTag": (0,),  # MLflow's entities (params are the config's keys)
    "metric_history": (1,), "_history": (2,),  # the service's readers
}
KEYWORDS = {"key", "name", "path", "artifact_path", "artifact_file"}


def _strings() -> dict[str, str]:
    return {k: v for k, v in vars(names).items() if k.isupper() and isinstance(v, str)}


PREFIXES = tuple(sorted(v for v in _strings().values() if v.endswith(("/", "."))))
SPELLED = {v for v in _strings().values() if ("/" in v or "." in v) and not v.endswith(("/", "."))}


def _is_name(text: str) -> bool:
    return not any(c.isspace() for c in text) and (text in SPELLED or text.startswith(PREFIXES))


def _literal(node: ast.AST | None) -> bool:
    return isinstance(node, ast.JoinedStr) or (isinstance(node, ast.Constant) and isinstance(node.value, str))


def _name_arguments(call: ast.Call) -> list[ast.AST]:
    func = call.func
    called = func.attr if isinstance(func, ast.Attribute) else func.id if isinstance(func, ast.Name) else None
    if called not in NAME_ARGUMENTS:
        return []
    args = [call.args[i] for i in NAME_ARGUMENTS[called] if i < len(call.args)]
    return args + [k.value for k in call.keywords if k.arg in KEYWORDS]


def python_violations(source: str) -> list[str]:
    """Where `source` writes an MLflow name as a literal: ``line: what``."""
    tree = ast.parse(source)
    prose = {id(node.value) for node in ast.walk(tree)
             if isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant)}
    out: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in prose:
            if _is_name(node.value):
                out.append((node.lineno, repr(node.value)))
        elif isinstance(node, ast.Call):
            out += [(a.lineno, f"a literal name argument of {ast.unparse(node.func)}")
                    for a in _name_arguments(node) if _literal(a)]
            out += [(key.lineno, "a literal key of tags={...}") for k in node.keywords
                    if k.arg == "tags" and isinstance(k.value, ast.Dict) for key in k.value.keys
                    if _literal(key)]
    return [f"{line}: {what}" for line, what in sorted(out)]


JINJA = re.compile(r"{{.*?}}|{%.*?%}", re.S)
QUOTED = re.compile(r"\"([^\"\n]*)\"|'([^'\n]*)'|`([^`]*)`")


def text_violations(source: str, *, jinja: bool) -> list[str]:
    """The quoted strings of `source` (of its Jinja expressions, with `jinja`) that are MLflow names."""
    parts = JINJA.findall(source) if jinja else [source]
    return [repr(s) for part in parts for m in QUOTED.finditer(part) for s in m.groups()
            if s is not None and _is_name(s)]


def _sources(suffix: str) -> list[Path]:
    return sorted(p for package in PACKAGES for p in (ROOT / package).rglob(f"*{suffix}")
                  if p.resolve() != NAMES_FILE and not p.name.endswith(".min.js"))


def test_the_checks_find_a_planted_literal():
    planted = '''
"""a docstring may say loss/dt"""
metrics["loss/dt"] = 1.0
tags = {f"runtime.{k}": v for k, v in facts.items()}
client.set_tag(run_id, "variant", "dt")
client.log_artifact(run_id, path, "checkpoint")
c.create_run(experiment, tags={"seed": "0"})
history = metric_history(run_id, "lr")
ok = {names.LOSS_DT: 1.0, "variant": "dt"}  # a plain word alone is any dictionary's key
'''
    assert python_violations(planted) == [
        "3: 'loss/dt'", "4: 'runtime.'", "5: a literal name argument of client.set_tag",
        "6: a literal name argument of client.log_artifact", "7: a literal key of tags={...}",
        "8: a literal name argument of metric_history"]
    page = '<p>No <code>similarity/*</code> yet</p>{% for k in [("eval/return_mean", "return")] %}'
    assert text_violations(page, jinja=True) == ["'eval/return_mean'"]
    assert text_violations('const key = "probe/state_r2";', jinja=False) == ["'probe/state_r2'"]


def test_the_names_are_distinct_and_the_families_known():
    values = list(_strings().values())
    assert len(values) == len(set(values))
    assert {names.LOSS_PREFIX, names.EVAL_PREFIX, names.PROBE_PREFIX, names.RUNTIME_PREFIX} <= set(PREFIXES)
    assert names.runtime_tag("device") == "runtime.device"


def test_no_python_source_spells_an_mlflow_name():
    files = _sources(".py")
    assert len(files) > 100 and ROOT / "condt" / "train.py" in files
    found = {str(p.relative_to(ROOT)): v for p in files if (v := python_violations(p.read_text()))}
    assert found == {}, "use condt.mlflow_names (add the name there if it is new)"


def test_no_template_or_script_spells_an_mlflow_name():
    pages, scripts = _sources(".html"), _sources(".js")
    assert pages and scripts
    found = {str(p.relative_to(ROOT)): v for p in pages + scripts
             if (v := text_violations(p.read_text(), jinja=p.suffix == ".html"))}
    assert found == {}, "pass the names in from Python (condt.mlflow_names)"


@pytest.mark.parametrize("ours, theirs", [
    (names.MLFLOW_RUN_NAME, "MLFLOW_RUN_NAME"), (names.MLFLOW_PARENT_RUN_ID, "MLFLOW_PARENT_RUN_ID"),
    (names.MLFLOW_SOURCE_TYPE, "MLFLOW_SOURCE_TYPE"), (names.MLFLOW_GIT_COMMIT, "MLFLOW_GIT_COMMIT"),
    (names.MLFLOW_DATASET_CONTEXT, "MLFLOW_DATASET_CONTEXT")])
def test_mlflows_own_tags_are_spelled_as_mlflow_spells_them(ours, theirs):
    from mlflow.utils import mlflow_tags

    assert ours == getattr(mlflow_tags, theirs)
