"""A real `mlflow server` process on 127.0.0.1 over a SQLite store, for the tests that talk to
MLflow's own REST API and UI (tests/condt/test_tracking.py, tests/service/test_mlflow_ui.py)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

BIN = Path(sys.executable).parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """`mlflow server` on `store` (a SQLite file) with artifacts under `artifacts`; `start` waits
    for /health (up to `start_timeout_s`: the server imports for a long while on a busy machine)."""

    def __init__(self, store: Path, artifacts: Path, start_timeout_s: float = 180.0) -> None:
        self.store, self.artifacts, self.port, self.proc = store, artifacts, free_port(), None
        self.start_timeout_s = start_timeout_s

    @property
    def uri(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self) -> None:
        env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}
        self.proc = subprocess.Popen(
            [str(BIN / "mlflow"), "server", "--backend-store-uri", f"sqlite:///{self.store}",
             "--artifacts-destination", str(self.artifacts), "--serve-artifacts", "--host",
             "127.0.0.1", "--port", str(self.port), "--workers", "1"], env=env,
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        deadline = time.monotonic() + self.start_timeout_s
        while time.monotonic() < deadline:
            try:
                if httpx.get(f"{self.uri}/health", timeout=2).status_code == 200:
                    return
            except httpx.HTTPError:
                time.sleep(0.3)
        self.stop()
        raise RuntimeError(f"mlflow server did not start in {self.start_timeout_s:.0f} s")

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=30)
