"""`benchmarks/import_cost.py`: the environment `make setup` makes has the bytecode of what it
installed (without it, every trial and every Ray process compiles mlflow and the rest anew)."""

from __future__ import annotations

import sys
from pathlib import Path

import import_cost
import pytest


def test_the_share_of_compiled_modules_reads_as_a_fraction():
    have, total = map(int, import_cost.compiled_share(sys.executable).split("/"))
    assert 0 <= have <= total and total > 1000  # mlflow, sympy, pandas, ray... are installed


@pytest.mark.skipif(not (Path(sys.prefix) / ".installed").exists(),
                    reason="not an environment made by `make setup` (.venv/.installed)")
def test_make_setup_installs_the_packages_with_their_bytecode():
    have, total = map(int, import_cost.compiled_share(sys.executable).split("/"))
    assert have >= 0.95 * total, f"{have} of {total} source files have bytecode (the Makefile's compileall)"


def test_an_import_is_timed_in_a_new_process():
    seconds = import_cost.import_seconds(sys.executable, "json")
    assert 0 < seconds < 5
