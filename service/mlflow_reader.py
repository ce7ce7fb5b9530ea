"""What the service reads back from MLflow: metric histories for the curves, and a trial's
record when its worker is gone. It only reads: what the controller writes (the store at start, a
killed or early-stopped run's status and reason) is `condt.tracking`'s.

The trial writes MLflow (`condt.tracking`) and hands the controller its numbers directly; MLflow
is read here only for the dashboard's curves (histories of finished runs never change, so they are
cached), for the commit each finished run ran at (its ``git_sha`` tag, cached too: the results
tables and their exports name it) and, after a controller restart found a run's actor gone, to
learn whether the trial had finished meanwhile. The client comes from `condt.tracking.client`.
"""

from __future__ import annotations

import json
import tempfile
import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from condt import mlflow_names as names
from condt import tracking
from condt.records import TrialOutcome
from condt.settings import set_environment
from service.jsonsafe import clean

# the controller downloads a small JSON artifact per recovered run: no progress bars for that
set_environment({"MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR": "false"}, keep_set=True)


def client():
    return tracking.client()


@dataclass
class Recorded:
    """A trial as its MLflow run records it."""

    status: str  # MLflow's: RUNNING, FINISHED, FAILED, KILLED, SCHEDULED
    error: str | None
    metrics: dict[str, float | None]
    outcome: TrialOutcome | None  # for a FINISHED run


def _history(c, run_id: str, name: str) -> list[dict[str, Any]]:
    points = sorted(c.get_metric_history(run_id, name), key=lambda m: (m.step, m.timestamp))
    return [{"step": int(m.step), "value": clean(float(m.value))} for m in points]


def _artifact_json(c, run_id: str, path: str) -> Any | None:
    with tempfile.TemporaryDirectory() as tmp:
        try:
            local = c.download_artifacts(run_id, path, tmp)
        except Exception:  # not logged (e.g. embeddings off) or the store is unreachable
            return None
        return json.loads(Path(local).read_text())


def read_record(run_id: str) -> Recorded:
    """The MLflow run's status, error, latest metrics and (finished) outcome. Raises if MLflow is
    unreachable or the run does not exist (the caller retries later)."""
    c = client()
    run = c.get_run(run_id)
    metrics = clean(dict(run.data.metrics))
    outcome = None
    if run.info.status == "FINISHED":
        evals: dict[int, dict[str, Any]] = {}  # step -> the evaluation's metrics
        for name in (names.EVAL_RETURN, names.EVAL_NORMALIZED):
            for point in _history(c, run_id, name):
                evals.setdefault(point["step"], {})[name] = point["value"]
        outcome = TrialOutcome.from_evals(
            [evals[step] for step in sorted(evals)], metrics.get(names.TIME_TOTAL),
            _artifact_json(c, run_id, names.EMBEDDINGS_ARTIFACT), run.data.tags.get(names.DATASET_SOURCE))
    return Recorded(run.info.status, run.data.tags.get(names.ERROR), metrics, outcome)


def full_record(run_id: str) -> dict[str, Any]:
    """Everything a results bundle keeps of an MLflow run (`service.bundles.export`): status and
    times, tags, params, every metric's whole history as [step, value, timestamp ms] in step order
    (a value that is not finite as None), and its dataset inputs. Raises if MLflow is unreachable
    or has no such run: a bundle never leaves a curve out unsaid."""
    c = client()
    run = c.get_run(run_id)
    metrics = {}
    for name in sorted(run.data.metrics):
        points = sorted(c.get_metric_history(run_id, name), key=lambda m: (m.step, m.timestamp))
        metrics[name] = [[int(m.step), clean(float(m.value)), int(m.timestamp)] for m in points]
    datasets = []
    for entry in (run.inputs.dataset_inputs if run.inputs else None) or []:
        d = entry.dataset
        context = next((t.value for t in entry.tags or [] if t.key == names.MLFLOW_DATASET_CONTEXT), None)
        datasets.append({"name": d.name, "digest": d.digest, "source_type": d.source_type,
                         "source": d.source, "schema": d.schema, "profile": d.profile, "context": context})
    return {"run_id": run_id, "status": run.info.status, "start_time": run.info.start_time,
            "end_time": run.info.end_time, "tags": dict(run.data.tags), "params": dict(run.data.params),
            "metrics": metrics, "datasets": datasets}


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


class _Reachability:
    """Whether the last read of MLflow worked: pages show a banner instead of an error while
    the server is away, and curves come back empty."""

    def __init__(self) -> None:
        self.problem: str | None = None
        self.since: float | None = None

    def failed(self, exc: BaseException) -> None:
        import time

        if self.since is None:
            self.since = time.time()
        self.problem = (f"MLflow at {tracking.tracking_uri()} is unreachable "
                        f"({type(exc).__name__}: {str(exc).splitlines()[0][:200] if str(exc) else ''}): "
                        "curves are unavailable until it answers; runs keep training and their "
                        "metrics are written when it is back")

    def ok(self) -> None:
        self.problem, self.since = None, None


reachability = _Reachability()


def mlflow_problem() -> str | None:
    """Why MLflow could not be read just now, if it could not."""
    return reachability.problem


def metric_history(run_id: str, name: str, *, final: bool = False) -> list[dict[str, Any]]:
    """[{step, value}] in step order (empty while MLflow is unreachable: see `mlflow_problem`);
    `final` (the run has ended) allows caching."""
    if final and (hit := _cache.get((run_id, name))) is not None:
        return hit
    try:
        points = _history(client(), run_id, name)
    except Exception as exc:
        reachability.failed(exc)
        return []
    reachability.ok()
    if final:
        _cache.put((run_id, name), points)
    return points


_commits: dict[str, str | None] = {}  # MLflow run id -> its commit, for runs that have ended
_commits_lock = threading.Lock()


def recorded_commit(sha: str | None) -> str | None:
    """A run's ``git_sha`` tag as the commit it ran at: None where it was not recorded (no tag,
    or ``unknown``: its code was not in a git checkout)."""
    sha = (sha or "").strip()
    return None if sha in ("", "unknown") else sha


def run_commit(run_id: str, *, final: bool = False) -> str | None:
    """The commit the MLflow run ran at (`recorded_commit` of its tag): None where it was not
    recorded, or while MLflow is unreachable (see `mlflow_problem`); `final` (the run has ended)
    allows caching."""
    if final:
        with _commits_lock:
            if run_id in _commits:
                return _commits[run_id]
    try:
        sha = recorded_commit(client().get_run(run_id).data.tags.get(names.GIT_SHA))
    except Exception as exc:
        reachability.failed(exc)
        return None
    reachability.ok()
    if final:
        with _commits_lock:
            _commits[run_id] = sha
    return sha


def metric_names(run_id: str) -> list[str]:
    try:
        names = sorted(client().get_run(run_id).data.metrics)
    except Exception as exc:
        reachability.failed(exc)
        return []
    reachability.ok()
    return names


PROBE_EVERY_S = 5.0  # /api/health is polled (load balancers, clients): one real try per 5 s
_last_probe = [0.0]


def probe() -> str | None:
    """Whether MLflow answers (for /api/health): None if it does, else the problem. Tries it at
    most every PROBE_EVERY_S; in between, the outcome of the last read or try stands."""
    import time

    if time.monotonic() - _last_probe[0] < PROBE_EVERY_S:
        return reachability.problem
    _last_probe[0] = time.monotonic()
    try:
        client().search_experiments(max_results=1)
    except Exception as exc:
        reachability.failed(exc)
        return reachability.problem
    reachability.ok()
    return None
