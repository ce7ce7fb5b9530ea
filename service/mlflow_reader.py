"""What the controller reads back from MLflow: a finished trial's outcome and metric histories.

MLflow is the record of every trial (the core logs there); the database copies the few numbers
the paper tables need when a run finishes. Histories for the dashboard's curves are read on
demand; those of finished runs never change, so they are cached.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from condt.tracking import tracking_uri

# the controller downloads two small JSON artifacts per finished run: no progress bars for that
os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")

EVAL_RETURN = "eval/return_mean"
EVAL_NORMALIZED = "eval/normalized_mean"
TOTAL_SECONDS = "time/total_seconds"


def client():
    from mlflow.tracking import MlflowClient

    return MlflowClient(tracking_uri=tracking_uri())


def finite(value: Any) -> float | None:
    if value is None:
        return None
    v = float(value)
    return v if math.isfinite(v) else None


@dataclass
class Outcome:
    status: str  # MLflow's: RUNNING, FINISHED, FAILED, KILLED, SCHEDULED
    error: str | None
    dataset_source: str | None
    eval_history: list[float | None]
    normalized_history: list[float | None]
    total_seconds: float | None
    metrics: dict[str, float | None]
    embeddings: dict[str, Any] | None
    resolved_config: dict[str, Any] | None


def _history(c, run_id: str, name: str) -> list[dict[str, Any]]:
    points = sorted(c.get_metric_history(run_id, name), key=lambda m: (m.step, m.timestamp))
    return [{"step": int(m.step), "value": finite(m.value)} for m in points]


def _artifact_json(c, run_id: str, path: str) -> Any | None:
    with tempfile.TemporaryDirectory() as tmp:
        try:
            local = c.download_artifacts(run_id, path, tmp)
        except Exception:  # not logged (e.g. embeddings off) or the store is unreachable
            return None
        return json.loads(Path(local).read_text())


def read_outcome(run_id: str, *, with_artifacts: bool = True) -> Outcome:
    """The MLflow run's status and the numbers the service keeps. Raises if MLflow is unreachable
    or the run does not exist (the caller retries later)."""
    c = client()
    run = c.get_run(run_id)
    metrics = {k: finite(v) for k, v in run.data.metrics.items()}
    finished = run.info.status == "FINISHED"
    return Outcome(
        status=run.info.status,
        error=run.data.tags.get("error"),
        dataset_source=run.data.tags.get("dataset_source"),
        eval_history=[p["value"] for p in _history(c, run_id, EVAL_RETURN)],
        normalized_history=[p["value"] for p in _history(c, run_id, EVAL_NORMALIZED)],
        total_seconds=metrics.get(TOTAL_SECONDS),
        metrics=metrics,
        embeddings=_artifact_json(c, run_id, "embeddings.json") if finished and with_artifacts else None,
        resolved_config=_artifact_json(c, run_id, "run_config.json") if finished and with_artifacts else None,
    )


def ensure_store() -> str:
    """Create the MLflow store and the 'condt' experiment once, here, before any worker starts:
    a fresh SQLite store migrated by two trials at the same moment fails ('duplicate column')."""
    from condt.tracking import experiment_id as condt_experiment

    return condt_experiment(client())


def mark_killed(run_id: str) -> None:
    """A run whose worker was killed by force: KILLED in MLflow, as the worker would have set."""
    c = client()
    if c.get_run(run_id).info.status == "RUNNING":
        c.set_terminated(run_id, "KILLED")


def experiment_id(run_id: str) -> str:
    return client().get_run(run_id).info.experiment_id


class _HistoryCache:
    """(run id, metric) -> history, for runs that have finished (their histories are final)."""

    def __init__(self, size: int = 4096) -> None:
        self._data: OrderedDict[tuple[str, str], list[dict[str, Any]]] = OrderedDict()
        self._size = size
        self._lock = threading.Lock()

    def get(self, key: tuple[str, str]) -> list[dict[str, Any]] | None:
        with self._lock:
            if key in self._data:
                self._data.move_to_end(key)
                return self._data[key]
        return None

    def put(self, key: tuple[str, str], value: list[dict[str, Any]]) -> None:
        with self._lock:
            self._data[key] = value
            self._data.move_to_end(key)
            while len(self._data) > self._size:
                self._data.popitem(last=False)


_cache = _HistoryCache()


def metric_history(run_id: str, name: str, *, final: bool = False) -> list[dict[str, Any]]:
    """[{step, value}] in step order; `final` (the run has ended) allows caching."""
    if final and (hit := _cache.get((run_id, name))) is not None:
        return hit
    points = _history(client(), run_id, name)
    if final:
        _cache.put((run_id, name), points)
    return points


def metric_names(run_id: str) -> list[str]:
    return sorted(client().get_run(run_id).data.metrics)
