"""The module's cluster: see `cluster_testing.Cluster`."""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
from cluster_testing import ROOT, Cluster


def _store_dataset(env: dict[str, str]) -> None:
    tests = str(ROOT / "tests")
    code = ("from condt.data import store; import sys; sys.path.append(%r); "
            "from small_datasets import rollout_dataset; "
            "store.save_dataset(rollout_dataset(episodes=40), "
            "store.dataset_id_for('hopper-medium', 'imported'))"
            % tests)
    subprocess.run([sys.executable, "-c", code], env=env, check=True, capture_output=True, timeout=180,
                   cwd=ROOT)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory, request):
    home = tmp_path_factory.mktemp("cluster_home")
    # Ray's unix socket paths must stay short: not under pytest's deep temporary folder
    temp = Path(tempfile.mkdtemp(prefix="ray-"))
    try:
        database_url = request.getfixturevalue("postgres_server")("condt_cluster")
    except pytest.skip.Exception as exc:  # visible in the report, and the cluster tests still run
        print(f"\ncluster tests: service state in SQLite ({exc})")
        database_url = f"sqlite:///{home / 'service.db'}"
    c = Cluster(home, temp, database_url)
    try:
        # the dataset and MLflow start beside Ray's nodes (two `ray start` of one host at once
        # time out: each waits for its raylet by the host's address)
        with ThreadPoolExecutor(2) as pool:
            beside = [pool.submit(_store_dataset, c.env), pool.submit(c.start_mlflow)]
            c.start_head()
            c.start_node("a")
            c.start_node("b")
            for f in beside:
                f.result()
        c.start_controller()
        yield c
    finally:
        c.stop_controller()
        c.stop_mlflow()
        c.stop_ray()
        shutil.rmtree(temp, ignore_errors=True)
        print(f"\ncluster logs: {c.logs}")
