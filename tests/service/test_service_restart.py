"""The controller is killed with SIGKILL mid-sweep and started again: nothing is lost, nothing
runs twice to completion, MLflow gets no duplicate point.

The controller is a real `condt serve` process with its embedded Ray (whose processes die with
it); each runs in its own session, and the test kills that process group at the end, so nothing
it started outlives the test.
"""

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
from service_testing import TINY, assert_no_duplicate_points, lean, mlflow_client, sweep_mlflow_runs, wait_for

pytestmark = pytest.mark.slow(reason="starts condt serve controller processes and SIGKILLs them mid-sweep")

# long enough that the trials are still training when the kill lands: the test sees step 40 and
# kills a request later, and on a loaded machine that request may take seconds
STEPS = 400
# a controller is ready when its embedded Ray has started: seconds here, but a minute or more on a
# loaded machine (Ray waits 30 s for its node, and the backend tries up to 3 times)
READY_S = 240
HTTP_S = 30  # a request to a controller on a loaded machine may take seconds
# upper bounds, not expectations: a trial's actor starts in ~10 s here, but in over a minute with
# two other Ray clusters and a test suite on the same 2 cores
START_S = 240
FINISH_S = 400
CONFIG = lean({**TINY, "train": {**TINY["train"], "steps": STEPS, "checkpoint_every": 20},
               "eval": {"episodes": 1, "every": 0, "max_steps": 30}})


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Controller:
    """`python -m lab serve` on a free loopback port, in a process group of its own."""

    def __init__(self, env: dict[str, str], log: Path) -> None:
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log = open(log, "ab")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "lab", "serve", "--host", "127.0.0.1", "--port", str(self.port)],
            env=env, stdout=self.log, stderr=subprocess.STDOUT, start_new_session=True)

    def ready(self) -> bool:
        try:
            return httpx.get(f"{self.url}/api/health", timeout=2).json()["scheduler"]["state"] == "running"
        except (httpx.HTTPError, KeyError, ValueError):
            assert self.proc.poll() is None, f"the controller exited ({self.proc.returncode})"
            return False

    def kill_group(self) -> None:
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        self.proc.wait(10)
        self.log.close()

    def sigkill(self) -> None:
        """SIGKILL to the controller process alone, as a crash would."""
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(10)
        time.sleep(1.0)  # Ray's processes notice their driver is gone
        self.kill_group()  # then clear what might linger (Ray's per-node agents)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                pass
        self.kill_group()


def _restart_and_finish(env: dict[str, str], log: Path, sweep_id: int, read):
    """A second controller on the same database: wait until the sweep has ended, and return it
    with `read(url, sweep)` (what the test needs from the API before the controller stops)."""
    second = Controller(env, log)
    try:
        wait_for(second.ready, READY_S, "the restarted controller")

        def finished():
            sweep = httpx.get(f"{second.url}/api/sweeps/{sweep_id}", timeout=HTTP_S).json()
            return sweep["status"] in ("succeeded", "failed", "cancelled") and sweep

        sweep = wait_for(finished, FINISH_S, "the sweep to finish after the restart")
        return sweep, read(second.url, sweep)
    finally:
        second.stop()


@pytest.fixture
def controller_env(stored_hopper, condt_home, tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("RAY_ADDRESS", "CONDT_API_TOKEN")}
    env.update(CONDT_HOME=str(condt_home), CONDT_DATABASE_URL=f"sqlite:///{tmp_path / 'controller.db'}",
               CONDT_POLL_INTERVAL_S="0.2", CONDT_RAY_NUM_CPUS="2",
               RAY_USAGE_STATS_ENABLED="0", MLFLOW_DISABLE_TELEMETRY="true")
    return env


def test_a_sigkilled_controller_restarts_and_finishes_every_run_exactly_once(controller_env, tmp_path):
    log = tmp_path / "controller.log"
    first = Controller(controller_env, log)
    try:
        wait_for(first.ready, READY_S, "the first controller")
        r = httpx.post(f"{first.url}/api/sweeps", timeout=HTTP_S, json={
            "variants": ["dt", "condt"], "datasets": ["hopper-medium"], "seeds": [0], "config": CONFIG})
        assert r.status_code == 201, r.text
        sweep_id = r.json()["id"]

        def mid_sweep():
            runs = httpx.get(f"{first.url}/api/sweeps/{sweep_id}", timeout=HTTP_S).json()["runs"]
            return any(run["step"] >= 40 for run in runs) and runs

        before = wait_for(mid_sweep, START_S, "a run 40 steps in")
    finally:
        first.sigkill()
    assert any(run["status"] == "running" for run in before)

    sweep, runs = _restart_and_finish(controller_env, log, sweep_id, lambda url, sweep: [
        httpx.get(f"{url}/api/runs/{run['id']}", timeout=HTTP_S).json() for run in sweep["runs"]])

    assert sweep["status"] == "succeeded", [(x["status"], x["error"]) for x in runs]
    resumed = [x for x in runs if x["attempts"] >= 2 and (x["resumed_from_step"] or 0) > 0]
    assert resumed, "no run resumed from a checkpoint"
    assert all(x["failures"] == 0 for x in runs)  # a controller restart is not the trial's failure

    from service.db import Database

    instance = Database(controller_env["CONDT_DATABASE_URL"]).instance_id
    mlflow_runs = sweep_mlflow_runs(sweep_id, instance_filter=instance)
    assert len(mlflow_runs) == 2  # one MLflow run per trial, across both controllers
    assert {r.info.run_id for r in mlflow_runs} == {x["mlflow_run_id"] for x in runs}
    client = mlflow_client()
    for run in mlflow_runs:
        assert run.info.status == "FINISHED"
        assert len(client.get_metric_history(run.info.run_id, "time/total_seconds")) == 1  # finished once
        pre = int(run.data.params["train.pretrain_steps"])  # 20 for ConDT, 0 for DT
        steps = [m.step for m in client.get_metric_history(run.info.run_id, "loss/dt")]
        assert steps == list(range(pre + 10, pre + STEPS + 1, 10))  # every point, each once
        assert_no_duplicate_points(run.info.run_id)


def test_a_sigkilled_controller_resumes_an_optuna_search_without_making_a_configuration_twice(
        controller_env, tmp_path):
    """One configuration at a time (max_concurrent 1): the kill lands while the searcher's second
    configuration trains, after it learnt the first one's result."""
    log = tmp_path / "controller.log"
    search = {"space": {"train.lr": {"loguniform": [1e-4, 3e-3]}}, "algorithm": "optuna",
              "num_samples": 3, "max_concurrent": 1, "metric": "loss/dt", "mode": "min", "seed": 3}
    first = Controller(controller_env, log)
    try:
        wait_for(first.ready, READY_S, "the first controller")
        r = httpx.post(f"{first.url}/api/sweeps", timeout=HTTP_S, json={
            "variants": ["dt"], "datasets": ["hopper-medium"], "seeds": [0], "config": CONFIG,
            "search": search})
        assert r.status_code == 201, r.text
        assert len(r.json()["runs"]) == 1  # the searcher's first configuration only
        sweep_id = r.json()["id"]

        def second_configuration_training():
            runs = httpx.get(f"{first.url}/api/sweeps/{sweep_id}", timeout=HTTP_S).json()["runs"]
            return any(x["config_index"] == 1 and x["step"] >= 40 for x in runs) and runs

        before = wait_for(second_configuration_training, 2 * START_S, "the second configuration 40 steps in")
    finally:
        first.sigkill()
    assert [x["config_index"] for x in before] == [0, 1]

    sweep, results = _restart_and_finish(controller_env, log, sweep_id, lambda url, _: httpx.get(
        f"{url}/api/sweeps/{sweep_id}/search", timeout=HTTP_S).json())

    assert sweep["status"] == "succeeded", [(x["status"], x["error"]) for x in sweep["runs"]]
    runs = sweep["runs"]
    assert sorted(x["config_index"] for x in runs) == [0, 1, 2]  # each configuration made once
    assert len({x["params"]["train.lr"] for x in runs}) == 3
    assert next(x for x in runs if x["config_index"] == 1)["attempts"] >= 2  # resumed, not remade
    assert [c["rank"] for c in results["configurations"]] == [1, 2, 3]

    from service.db import Database
    from service.models import Sweep
    from service.search.searchers import Suggester

    db = Database(controller_env["CONDT_DATABASE_URL"])
    with db.session() as s:
        row = s.get(Sweep, sweep_id)
        suggester = Suggester(row.search, row.searcher_state)
    study = suggester.searcher._ot_study
    assert [t.state.name for t in study.trials] == ["COMPLETE"] * 3  # the study saw all three, once
    losses = {round(x["latest_metrics"]["loss/dt"], 9) for x in runs}
    assert {round(t.value, 9) for t in study.trials} == losses
    assert len(sweep_mlflow_runs(sweep_id, instance_filter=db.instance_id)) == 3
