"""The scheduler's jobs, each alone: the connection's one retry helper (for Ray and for the MLflow
store), without a cluster."""

from __future__ import annotations

import threading

import pytest

from service.scheduler import connection
from worker.ray_backend import EmbeddedRayFailed, EmbeddedRayTimeout


class Flaky:
    """Fails its first `failures` calls with `error`, then answers."""

    def __init__(self, failures: int, error: Exception) -> None:
        self.failures, self.error, self.calls = failures, error, 0

    def __call__(self) -> None:
        self.calls += 1
        if self.calls <= self.failures:
            raise self.error


def test_retry_reports_each_failure_and_returns_once_the_attempt_answers():
    reported: list[str] = []
    attempt = Flaky(2, ConnectionError("refused"))
    ok = connection.retry(attempt, lambda exc: f"no: {exc}", reported.append, threading.Event(),
                          every_s=0.01)
    assert ok and attempt.calls == 3 and reported == ["no: refused", "no: refused"]


def test_retry_stops_when_asked_and_raises_what_retrying_cannot_fix():
    stop = threading.Event()
    stop.set()
    attempt = Flaky(0, ConnectionError())
    assert connection.retry(attempt, str, print, stop) is False and attempt.calls == 0
    with pytest.raises(EmbeddedRayFailed):
        connection.retry(Flaky(5, EmbeddedRayFailed("no ray here")), str, print, threading.Event(),
                         every_s=0.01, fatal=(EmbeddedRayFailed,))


def test_connect_retries_ray_then_the_mlflow_store_and_says_what_it_waits_for(monkeypatch):
    class Backend:
        address = "10.255.255.1:6379"
        connect = Flaky(1, EmbeddedRayTimeout("the embedded Ray did not start in 60 s"))

    store = Flaky(1, OSError("disk full"))
    monkeypatch.setattr(connection.mlflow_reader, "ensure_store", store)
    monkeypatch.setattr(connection, "RETRY_EVERY_S", 0.01)
    reported: list[str] = []
    assert connection.connect(Backend(), reported.append, threading.Event())
    assert Backend.connect.calls == 2 and store.calls == 2
    ray, mlflow = reported
    assert "did not start in 60 s; trying again every 0 s" in ray
    assert mlflow.startswith("cannot open the MLflow store") and "OSError: disk full" in mlflow
    assert connection.ray_problem("10.0.0.1:6379")(ConnectionError("refused")).startswith(
        "cannot reach the Ray cluster at 10.0.0.1:6379 (ConnectionError: refused)")
