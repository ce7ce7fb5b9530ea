"""condt.tracking against a real `mlflow server` that goes away: a trial's points are kept while
it is down, written once it is back, none lost and none twice; logging never waits on it."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from condt.config import RunConfig

BIN = Path(sys.executable).parent


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    def __init__(self, root: Path) -> None:
        self.root, self.port, self.proc = root, _port(), None

    @property
    def uri(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self) -> None:
        env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}
        self.proc = subprocess.Popen(
            [str(BIN / "mlflow"), "server", "--backend-store-uri", f"sqlite:///{self.root / 'm.db'}",
             "--artifacts-destination", str(self.root / "art"), "--serve-artifacts", "--host",
             "127.0.0.1", "--port", str(self.port), "--workers", "1"], env=env,
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            try:
                if httpx.get(f"{self.uri}/health", timeout=2).status_code == 200:
                    return
            except httpx.HTTPError:
                time.sleep(0.3)
        raise RuntimeError("mlflow server did not start in 90 s")

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=30)


@pytest.fixture
def server(tmp_path, monkeypatch):
    s = Server(tmp_path)
    s.start()
    monkeypatch.setenv("MLFLOW_TRACKING_URI", s.uri)
    yield s
    s.stop()


@pytest.mark.slow(reason="starts an mlflow server process, stops it and starts it again")
def test_points_logged_while_the_server_is_down_are_written_when_it_is_back(server):
    from mlflow.tracking import MlflowClient

    from condt.tracking import MLflowRun

    run = MLflowRun(RunConfig(variant="dt", dataset="hopper-medium"), {"source": "test"}, key="k1")
    run.log_metrics(1, {"loss/dt": 1.0})
    server.stop()
    t0 = time.monotonic()
    for step in range(2, 40):
        run.log_metrics(step, {"loss/dt": 1.0 / step})
    assert time.monotonic() - t0 < 15  # one failed try, then kept without waiting
    assert run.unreachable_since is not None and len(run._pending_metrics) == 38
    server.start()  # the same store, the same port
    assert run.flush(force=True) and run.unreachable_since is None
    run.log_metrics(40, {"loss/dt": 0.01})
    steps = [m.step for m in MlflowClient(server.uri).get_metric_history(run.run_id, "loss/dt")]
    assert sorted(steps) == list(range(1, 41))


def test_a_server_that_never_answers_fails_the_run_saying_where_and_how_long(monkeypatch):
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"http://127.0.0.1:{_port()}")
    monkeypatch.setenv("CONDT_MLFLOW_WAIT_S", "1")
    from condt.tracking import MLflowRun

    with pytest.raises(RuntimeError, match=r"MLflow at http://127\.0\.0\.1:\d+ did not answer for 1 s"):
        MLflowRun(RunConfig(variant="dt", dataset="hopper-medium"), {"source": "test"}, key="k2")
