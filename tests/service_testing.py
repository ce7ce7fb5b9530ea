"""Shared by tests/service and tests/worker: a stored small dataset, a real local Ray, a live app.

The fixtures are re-exported by those directories' conftest.py. Everything is real: Ray
(`ray.init(num_cpus=2)` on 127.0.0.1), the MLflow SQLite store under the session's $CONDT_HOME, a
SQLite service database per app. Sizes are tiny.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

SUMMARY: list[str] = []  # lines for the end of the test report (e.g. the fuzzer's request count)

# One trial in about a second of training: the paper's model shrunk, short evaluations.
TINY: dict[str, Any] = {
    "model": {"embed_dim": 32, "n_layer": 1, "context_length": 5},
    "train": {"steps": 60, "pretrain_steps": 20, "warmup_steps": 5, "log_every": 10,
              "checkpoint_every": 10, "batch_size": 16},
    "contrastive": {"batch_size": 8, "num_buckets": 8},
    "eval": {"episodes": 2, "every": 30, "max_steps": 50},
}
# Long enough (several seconds) to act on a run while it trains: kill it, cancel it.
LONG: dict[str, Any] = {**TINY, "train": {**TINY["train"], "steps": 600, "checkpoint_every": 20},
                        "eval": {"episodes": 1, "every": 0, "max_steps": 30}}


def lean(config: dict[str, Any]) -> dict[str, Any]:
    """`config` without the end-of-run work that only some tests read: Fig. 4's embedding export
    (a 300-point exact t-SNE, most of a tiny trial's time) and the state-information probe
    (``probe/*``). For tests whose assertions read neither."""
    return {**config, "eval": {**config["eval"], "export_embeddings": False, "state_probe_size": 0}}


@pytest.fixture(scope="session")
def stored_hopper(condt_home):
    """A small real Hopper dataset in the store under the registry name hopper-medium."""
    from small_datasets import rollout_dataset

    from condt.data.store import save_dataset

    ds = rollout_dataset()
    ds.source = "generated:test-rollouts"
    return save_dataset(ds)


def _postgres_bin() -> Path | None:
    found = sorted(Path("/usr/lib/postgresql").glob("*/bin/postgres"))
    return found[-1].parent if found else None


@pytest.fixture(scope="session")
def postgres_server():
    """A real PostgreSQL server (Debian's packages) on 127.0.0.1 and a free port, its own data
    directory, stopped at the end; skipped, saying why, where the packages are not installed.
    Yields a function that makes a fresh database and returns its SQLAlchemy URL."""
    import os
    import shutil
    import socket
    import subprocess

    bin_dir = _postgres_bin()
    if bin_dir is None:
        pytest.skip("PostgreSQL is not installed (apt-get install -y postgresql); .ci/run installs it")
    as_postgres: list[str] = []
    if os.geteuid() == 0:  # the server refuses to run as root: Debian's postgres user runs it
        if shutil.which("runuser") is None:
            pytest.skip("running as root without runuser: cannot start PostgreSQL as its own user")
        as_postgres = ["runuser", "-u", "postgres", "--"]
    import tempfile

    # not under pytest's root-only temporary folder: the postgres user must reach it
    base = Path(tempfile.mkdtemp(prefix="condt-postgres-"))
    data, sockets = base / "data", base / "sockets"
    sockets.mkdir()
    if as_postgres:
        shutil.chown(base, "postgres")
        shutil.chown(sockets, "postgres")
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    subprocess.run([*as_postgres, str(bin_dir / "initdb"), "-D", str(data), "-U", "postgres",
                    "--auth=trust", "-E", "UTF8"], check=True, capture_output=True, timeout=120)
    log = base / "server.log"
    subprocess.run([*as_postgres, str(bin_dir / "pg_ctl"), "-D", str(data), "-l", str(log), "-w",
                    "-t", "60", "-o", f"-c listen_addresses=127.0.0.1 -p {port} -k {sockets} "
                    "-c fsync=off -c max_connections=200", "start"],
                   check=True, capture_output=True, timeout=90)
    made = []

    def new_database(name: str) -> str:
        subprocess.run([str(bin_dir / "createdb"), "-h", "127.0.0.1", "-p", str(port), "-U",
                        "postgres", name], check=True, capture_output=True, timeout=30)
        made.append(name)
        return f"postgresql+psycopg://postgres@127.0.0.1:{port}/{name}"

    try:
        yield new_database
    finally:
        subprocess.run([*as_postgres, str(bin_dir / "pg_ctl"), "-D", str(data), "-m", "fast", "-w",
                        "stop"], capture_output=True, timeout=60)
        shutil.rmtree(base, ignore_errors=True)


@pytest.fixture(scope="session")
def local_ray(condt_home):
    import ray

    from worker.ray_backend import EMBEDDED_START_TRIES, _kill_new_descendants, descendants, is_start_timeout

    for attempt in range(1, EMBEDDED_START_TRIES + 1):
        if ray.is_initialized():
            break
        before = descendants()
        try:
            # one GPU declared: Ray counts it without a device (its CUDA_VISIBLE_DEVICES names a
            # GPU that CPU-only torch never sees), so GPU reservations are scheduled as on a GPU node
            ray.init(num_cpus=2, num_gpus=1, include_dashboard=False, _node_ip_address="127.0.0.1",
                     namespace="condt", log_to_driver=False)
        except Exception as exc:  # a busy machine: retried as the service's own start is
            if not is_start_timeout(exc) or attempt == EMBEDDED_START_TRIES:
                raise
            ray.shutdown()
            _kill_new_descendants(before)
    yield ray
    ray.shutdown()


@contextmanager
def settings_env(**values: str) -> Iterator[None]:
    """CONDT_* settings for one app; the cached settings are rebuilt on entry and exit."""
    from service.core.config import get_settings

    with pytest.MonkeyPatch.context() as mp:
        for key, value in values.items():
            mp.setenv(key, value)
        get_settings.cache_clear()
        try:
            yield
        finally:
            get_settings.cache_clear()
    get_settings.cache_clear()


@contextmanager
def live_client(db_path: Path | str, *, scheduler: bool = True, **env: str):
    """A TestClient over the real app (`db_path`: a SQLite file, or any database URL); with
    `scheduler`, the scheduler thread runs on Ray."""
    from fastapi.testclient import TestClient

    from lab.app import create_app

    url = db_path if isinstance(db_path, str) and "://" in db_path else f"sqlite:///{db_path}"
    # the tests' shared Ray declares one GPU (`local_ray`) that a CPU-only torch cannot use: its
    # 'auto' runs reserve none unless a test asks (tests/service/test_resources.py), so they run
    # side by side as before and train on the CPU on any machine
    values = {"CONDT_DATABASE_URL": url, "CONDT_POLL_INTERVAL_S": "0.2",
              "CONDT_CANCEL_GRACE_S": "5", "CONDT_WORKER_LINGER_S": "30", "CONDT_GPUS_PER_RUN": "0", **env}
    with settings_env(**values):
        app = create_app(scheduler=scheduler)
        with TestClient(app) as client:
            yield client


def wait_for(probe: Callable[[], Any], timeout: float, what: str, interval: float = 0.25) -> Any:
    """Call `probe` until it returns something truthy; fail with its last value after `timeout`."""
    deadline = time.monotonic() + timeout
    last = None
    while time.monotonic() < deadline:
        last = probe()
        if last:
            return last
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}; last: {last!r}")


def mlflow_client():
    from mlflow.tracking import MlflowClient

    from condt.tracking import tracking_uri

    return MlflowClient(tracking_uri=tracking_uri())


def sweep_mlflow_runs(sweep_id: int, instance_filter: str | None = None) -> list:
    """The MLflow runs the service made for one sweep (tag condt.sweep_id; optionally only those of
    one controller instance, via the condt.run_key prefix). Sweep ids restart at 1 in every
    service database while the session's MLflow store is shared: pass the instance whenever
    another module may have made sweeps."""
    client = mlflow_client()
    exp = client.get_experiment_by_name("condt")
    runs = client.search_runs([exp.experiment_id], f"tags.`condt.sweep_id` = '{sweep_id}'",
                              max_results=1000)
    if instance_filter:
        runs = [r for r in runs if r.data.tags.get("condt.run_key", "").startswith(instance_filter)]
    return runs


def assert_no_duplicate_points(run_id: str) -> None:
    client = mlflow_client()
    for key in client.get_run(run_id).data.metrics:
        steps = [m.step for m in client.get_metric_history(run_id, key)]
        assert len(steps) == len(set(steps)), f"{key} has duplicated steps: {sorted(steps)}"
