"""The scheduler's jobs, each alone: the connection's one retry helper (for Ray and for the MLflow
store), without a cluster."""

from __future__ import annotations

import threading
import time

import pytest
from service_testing import wait_for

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


def test_connect_retries_ray_and_the_mlflow_store_and_says_what_it_waits_for(monkeypatch):
    class Backend:
        address = "10.255.255.1:6379"
        connect = Flaky(1, EmbeddedRayTimeout("the embedded Ray did not start in 60 s"))

    store = Flaky(1, OSError("disk full"))
    monkeypatch.setattr(connection, "ensure_store", store)
    monkeypatch.setattr(connection, "RETRY_EVERY_S", 0.01)
    reported: list[str] = []
    assert connection.connect(Backend(), reported.append, threading.Event())
    assert Backend.connect.calls == 2 and store.calls == 2
    assert len(reported) == 2  # one each, in whichever order the two attempts failed
    ray = next(r for r in reported if "did not start" in r)
    mlflow = next(r for r in reported if r is not ray)
    assert "did not start in 60 s; trying again every 0 s" in ray
    assert mlflow.startswith("cannot open the MLflow store") and "OSError: disk full" in mlflow
    assert connection.ray_problem("10.0.0.1:6379")(ConnectionError("refused")).startswith(
        "cannot reach the Ray cluster at 10.0.0.1:6379 (ConnectionError: refused)")


def test_the_mlflow_store_opens_while_ray_starts_and_stops_trying_when_ray_cannot(monkeypatch):
    """The store's opening (seconds: MLflow's import and schema check) runs beside Ray's start,
    not after it; where the embedded Ray cannot start at all, the store's retries end with it
    and report nothing after the failure."""
    opened_during: list[bool] = []
    store_opened = threading.Event()

    def ensure_store():
        store_opened.set()

    class Backend:
        address = None

        @staticmethod
        def connect():
            opened_during.append(store_opened.wait(5))  # the store opens meanwhile

    monkeypatch.setattr(connection, "ensure_store", ensure_store)
    assert connection.connect(Backend(), print, threading.Event()) and opened_during == [True]

    failing_store = Flaky(10**6, OSError("disk full"))
    monkeypatch.setattr(connection, "ensure_store", failing_store)
    monkeypatch.setattr(connection, "RETRY_EVERY_S", 0.01)

    class NoRay:
        address = None

        @staticmethod
        def connect():
            wait_for(lambda: failing_store.calls >= 2, 5, "the store to be tried meanwhile", interval=0.01)
            raise EmbeddedRayFailed("RAY_TMPDIR is not writable")

    reported: list[str] = []
    with pytest.raises(EmbeddedRayFailed):
        connection.connect(NoRay(), reported.append, threading.Event())
    calls, count = failing_store.calls, len(reported)
    time.sleep(0.2)
    assert failing_store.calls == calls and len(reported) == count  # it stopped with Ray's failure


def test_the_search_driver_stops_a_configuration_that_trails_at_a_rung_without_ray(tmp_path, stored_hopper):
    """ASHA's verdicts through the driver alone, on a real database: configuration 1 trails
    configuration 0 at the first rung, so both of its seeds stop; configuration 0 goes on."""
    from service_testing import TINY
    from sqlalchemy import select

    from condt.records import TrialState
    from service.api.schemas.requests import SweepCreate
    from service.db import Database
    from service.models import Run
    from service.scheduler.searches import SearchDriver
    from service.sweeps import submit_sweep

    payload = SweepCreate.model_validate({
        "variants": ["dt"], "datasets": ["hopper-medium"], "seeds": [0, 1], "config": TINY,
        "search": {"algorithm": "grid", "space": {"train.lr": {"grid": [1e-3, 1e-9]}},
                   "metric": "loss/dt", "mode": "min", "early_stop": "asha", "asha": {"grace_period": 10}}})
    db = Database(f"sqlite:///{tmp_path / 'service.db'}")
    db.create_all()
    reported: list[str] = []
    driver = SearchDriver(db, reported.append, threading.Event())
    try:
        with db.session() as s:
            submit_sweep(s, payload)
        with db.session() as s:
            good, good_seed, bad, bad_seed = s.scalars(select(Run).order_by(Run.id)).all()
            for run in (good, good_seed, bad, bad_seed):
                run.status = "running"
            for run, loss in ((good, 0.3), (bad, 0.9)):  # both at main step 10, the first rung
                driver.judge(run, TrialState(phase="running", metrics={"loss/dt": loss},
                                             metric_steps={"loss/dt": 10}))
            s.commit()
            statuses = [r.status for r in (good, good_seed, bad, bad_seed)]
            assert statuses == ["running", "running", "stopped", "stopped"]
            assert "above the cutoff 0.3 that 1 earlier run set at the rung of 10" in bad.stop_reason
            assert bad_seed.stop_reason.startswith(f"stopped with run #{bad.id}")
    finally:
        db.dispose()
    assert reported == []
