"""Test-wide setup: an isolated data home, offline flags, and small real datasets."""

from __future__ import annotations

import os

import pytest
from service_testing import postgres_server  # noqa: F401  (one PostgreSQL server for the session)
from small_datasets import rollout_dataset

os.environ["HF_HUB_OFFLINE"] = "1"
os.environ["MLFLOW_DISABLE_TELEMETRY"] = "true"
os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
os.environ.pop("MLFLOW_TRACKING_URI", None)


@pytest.fixture(scope="session", autouse=True)
def condt_home(tmp_path_factory):
    """Every test session gets its own $CONDT_HOME: nothing touches ~/.condt."""
    home = tmp_path_factory.mktemp("condt_home")
    old = os.environ.get("CONDT_HOME")
    os.environ["CONDT_HOME"] = str(home)
    os.environ["MINARI_DATASETS_PATH"] = str(home / "datasets")
    yield home
    if old is None:
        os.environ.pop("CONDT_HOME", None)
    else:
        os.environ["CONDT_HOME"] = old


@pytest.fixture(scope="session")
def hopper_small():
    return rollout_dataset()


_SLOW_DESELECTED: dict[str, int] = {}  # reason -> tests that `-m "not slow"` left out


def pytest_deselected(items):
    for item in items:
        marker = item.get_closest_marker("slow")
        if marker is not None:
            reason = marker.kwargs.get("reason") or (marker.args[0] if marker.args else "marked slow")
            _SLOW_DESELECTED[reason] = _SLOW_DESELECTED.get(reason, 0) + 1


def pytest_terminal_summary(terminalreporter):
    """Under `make test`, what the fast tier left out and why (`make test-all` runs it)."""
    if _SLOW_DESELECTED:
        total = sum(_SLOW_DESELECTED.values())
        terminalreporter.write_line(f"slow tests not run ({total}; `make test-all` runs them):")
        for reason, n in sorted(_SLOW_DESELECTED.items(), key=lambda kv: -kv[1]):
            terminalreporter.write_line(f"  {n:3d}  {reason}")
