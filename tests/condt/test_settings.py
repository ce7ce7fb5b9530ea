"""The settings objects: typed reads of the environment, a getter that is never stale, the one
place each layer reads its variables, and docs/settings.md generated from them."""

from __future__ import annotations

import ast
import os
from pathlib import Path

import pytest

import condt
from condt import settings
from condt.settings import Settings, get_settings, read

ROOT = Path(condt.__file__).resolve().parents[1]
SETTINGS_MODULES = {"condt/settings.py", "worker/settings.py", "service/core/config.py"}


def test_each_field_is_parsed_into_its_type_and_an_empty_variable_is_unset():
    s = read(Settings, {"CONDT_HOME": "~/data", "CONDT_MLFLOW_WAIT_S": "2.5", "CONDT_CPU_KERNELS": "0",
                        "CONDT_URL": "", "DNNL_MAX_CPU_ISA": "AVX2", "CUDA_VISIBLE_DEVICES": ""})
    assert s.home == Path("~/data").expanduser() and s.mlflow_wait_s == 2.5 and s.cpu_kernels is False
    assert s.url == Settings().url  # empty: the default
    assert s.onednn_max_cpu_isa == "AVX2"  # the second name, where the first is unset
    assert s.cuda_visible_devices == ""  # empty is a value here: no GPU
    assert read(Settings, {"ONEDNN_MAX_CPU_ISA": "AVX512_CORE", "DNNL_MAX_CPU_ISA": "AVX2"}
                ).onednn_max_cpu_isa == "AVX512_CORE"
    assert read(Settings, {}) == Settings()
    for word, value in (("1", True), ("TRUE", True), ("on", True), ("no", False), ("Off", False)):
        assert read(Settings, {"HF_HUB_OFFLINE": word}).hf_hub_offline is value
    with pytest.raises(ValueError, match="CONDT_MLFLOW_WAIT_S must be a float, got 'soon'"):
        read(Settings, {"CONDT_MLFLOW_WAIT_S": "soon"})
    with pytest.raises(ValueError, match="CONDT_CPU_KERNELS must be 1 or 0"):
        read(Settings, {"CONDT_CPU_KERNELS": "maybe"})


def test_the_getter_is_cached_until_one_of_its_variables_changes(monkeypatch):
    monkeypatch.setenv("CONDT_MLFLOW_WAIT_S", "3")
    first = get_settings()
    assert first.mlflow_wait_s == 3 and get_settings() is first
    monkeypatch.setenv("UNRELATED_VARIABLE", "x")
    assert get_settings() is first
    monkeypatch.setenv("CONDT_MLFLOW_WAIT_S", "4")
    assert get_settings().mlflow_wait_s == 4


def test_the_environment_the_core_sets_for_libraries_and_children(monkeypatch):
    monkeypatch.setenv("CONDT_TEST_A", "kept")
    monkeypatch.delenv("CONDT_TEST_B", raising=False)
    settings.set_environment({"CONDT_TEST_A": "new", "CONDT_TEST_B": "set"}, keep_set=True)
    assert (os.environ["CONDT_TEST_A"], os.environ["CONDT_TEST_B"]) == ("kept", "set")
    monkeypatch.delenv("CONDT_TEST_B")
    with settings.scoped_environment(CONDT_TEST_A="inside", CONDT_TEST_B="inside"):
        assert os.environ["CONDT_TEST_A"] == os.environ["CONDT_TEST_B"] == "inside"
    assert os.environ["CONDT_TEST_A"] == "kept" and "CONDT_TEST_B" not in os.environ
    child = settings.child_environment(CONDT_TEST_B="child")
    assert child["CONDT_TEST_A"] == "kept" and child["CONDT_TEST_B"] == "child"
    assert "CONDT_TEST_B" not in os.environ


def _environment_uses(path: Path) -> list[int]:
    """The lines of `path` that touch the process environment (``os.environ``, ``os.getenv``,
    ``os.putenv``, ``os.unsetenv``, or any name imported from os for it)."""
    lines = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id == "os" \
                and node.attr in ("environ", "getenv", "putenv", "unsetenv", "environb"):
            lines.append(node.lineno)
        elif isinstance(node, ast.ImportFrom) and node.module == "os" and \
                {a.name for a in node.names} & {"environ", "getenv", "putenv", "unsetenv"}:
            lines.append(node.lineno)
    return lines


def test_only_the_settings_modules_touch_the_environment():
    found = {}
    for package in ("condt", "worker", "service"):
        for path in (ROOT / package).rglob("*.py"):
            name = path.relative_to(ROOT).as_posix()
            if name not in SETTINGS_MODULES and (lines := _environment_uses(path)):
                found[name] = lines
    assert found == {}, "read settings through the layer's settings object, write through condt.settings"


def test_the_settings_doc_is_the_generated_one():
    from lab import settings as doc

    assert doc.documented(doc.DOC.read_text()) == doc.generated(), \
        "docs/settings.md is out of date: run `python -m lab.settings --write`"
    rows = settings.describe(Settings)
    assert ("`CONDT_HOME`", "path", "`~/.condt`") == rows[0][:3]
    assert all(row[3] for row in rows)  # every setting says what it is
