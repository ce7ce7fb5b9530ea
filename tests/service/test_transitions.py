"""The scheduler's state transitions alone: plain run rows and trial states, no Ray, no database."""

from __future__ import annotations

import pytest

from condt.config import RunConfig
from condt.records import TrialOutcome, TrialState
from service.models import Run
from service.transitions import needs, on_report, resources_problem, succeed, worker_gone

WORKER = {"actor": "condt-x-run1-a1", "attempt": 1, "pid": 1, "node": "n", "torch_threads": 1,
          "runtime": None}


def _run(**values) -> Run:
    fields = {"id": 1, "sweep_id": 1, "variant": "dt", "dataset": "hopper-medium", "seed": 0,
              "status": "queued", "step": 0, "total_steps": 120, "latest_metrics": {},
              "checkpoint_dir": "/tmp/x", "attempts": 1, "failures": 0, "actor_name": "a1",
              "error": None, "started_at": None, "finished_at": None}
    return Run(**(fields | values))


def _outcome(**values) -> TrialOutcome:
    return TrialOutcome(**({"eval_history": [10.0, float("nan")], "normalized_history": [1.0, None],
                            "total_seconds": 3.5, "embeddings": {"x": [0.0], "y": [1.0]},
                            "dataset_source": "generated:x"} | values))


def test_a_first_report_makes_a_queued_run_running_and_copies_its_progress():
    run = _run(error="waiting for resources: ...")
    verdict = on_report(run, TrialState(phase="running", step=30, total_steps=120,
                                        metrics={"loss/dt": 0.5}, mlflow_run_id="m1"), WORKER)
    assert verdict == "running"
    assert (run.status, run.step, run.mlflow_run_id, run.error) == ("running", 30, "m1", None)
    assert run.started_at is not None and run.worker == WORKER
    assert run.latest_metrics == {"loss/dt": 0.5}


def test_metrics_of_a_resumed_attempt_merge_with_the_earlier_ones():
    run = _run(status="running", latest_metrics={"loss/dt": 0.9, "eval/return_mean": 12.0})
    on_report(run, TrialState(phase="running", step=40, metrics={"loss/dt": 0.4}), WORKER)
    assert run.latest_metrics == {"loss/dt": 0.4, "eval/return_mean": 12.0}


def test_success_keeps_the_trials_numbers_with_nan_cleaned():
    run = _run(status="running", step=110)
    state = TrialState(phase="succeeded", step=120, total_steps=120, outcome=_outcome(),
                       metrics={"eval/return_mean": float("inf")})
    assert on_report(run, state, WORKER) == "done"
    assert run.status == "succeeded" and run.step == 120 and run.finished_at is not None
    assert run.eval_history == [10.0, None] and run.normalized_history == [1.0, None]
    assert run.total_seconds == 3.5 and run.embeddings == {"x": [0.0], "y": [1.0]}
    assert run.dataset_source == "generated:x" and run.latest_metrics == {"eval/return_mean": None}


@pytest.mark.parametrize("phase, status", [("failed", "failed"), ("cancelled", "cancelled")])
def test_a_trial_that_ended_otherwise_ends_the_run(phase, status):
    run = _run(status="running")
    state = TrialState(phase=phase, step=50, error="ValueError: bad", traceback="tb")
    assert on_report(run, state, WORKER) == "done"
    assert run.status == status and run.finished_at is not None
    if phase == "failed":
        assert (run.error, run.error_detail) == ("ValueError: bad", "tb")


def test_a_lost_worker_requeues_the_run_until_the_retries_are_spent():
    run = _run(status="running")
    worker_gone(run, "node died", failure=True, max_retries=2)
    assert (run.status, run.failures, run.actor_name) == ("queued", 1, None)
    assert "retry 1 of 2" in run.error
    run.actor_name = "a2"
    worker_gone(run, "node died", failure=True, max_retries=2)
    worker_gone(run, "node died again", failure=True, max_retries=2)
    assert run.status == "failed" and run.failures == 3
    assert "died 3 times" in run.error and "/api/runs/1/retry" in run.error


def test_a_controller_restart_requeues_without_counting_a_failure():
    run = _run(status="running")
    worker_gone(run, "the controller restarted", failure=False, max_retries=0)
    assert (run.status, run.failures, run.error) == ("queued", 0, None)


def test_a_recovered_outcome_also_merges_the_recorded_metrics():
    run = _run(status="running", latest_metrics={"loss/dt": 1.0})
    succeed(run, _outcome(), {"eval/return_mean": 10.0})
    assert run.latest_metrics == {"loss/dt": 1.0, "eval/return_mean": 10.0}


def test_resources_a_run_needs_and_when_the_cluster_cannot_give_them():
    cfg = RunConfig().with_overrides({"train.threads": 4, "device": "cuda:0"})
    assert needs(cfg, 1) == (4, 1, None) and needs(RunConfig(), 2) == (2, 0, None)
    assert resources_problem(1, 0, {}) is None  # not known yet: try
    assert resources_problem(2, 0, {"CPU": 2.0}) is None
    problem = resources_problem(4, 1, {"CPU": 2.0})
    assert "needs 4 CPU and 1 GPU" in problem and "has 2 CPU and 0 GPU" in problem


def test_a_sweeps_resources_set_what_its_trials_reserve():
    from service.resources import ATARI_MEMORY_GB, GB

    auto = RunConfig().with_overrides({"device": "auto"})
    assert needs(auto, 1) == (1, 0, None)  # auto on a cluster without GPUs: none, it trains on the CPU
    assert needs(auto, 1, {"gpus_per_trial": 0.25}) == (1, 0, None)
    # ... on a cluster with GPUs: the sweep's gpus_per_trial, else the service's CONDT_GPUS_PER_RUN
    assert needs(auto, 1, {"gpus_per_trial": 0.25}, cluster_gpus=2) == (1, 0.25, None)
    assert needs(auto, 1, cluster_gpus=2) == (1, 1, None)
    assert needs(auto, 1, cluster_gpus=2, gpus_per_run=0.5) == (1, 0.5, None)
    assert needs(auto, 1, {"gpus_per_trial": 0}, cluster_gpus=2) == (1, 0, None)  # 0: kept on CPUs
    assert needs(RunConfig(), 1, {"gpus_per_trial": 0.5}, cluster_gpus=2).num_gpus == 0  # device cpu
    assert needs(RunConfig(device="cuda"), 1, gpus_per_run=0).num_gpus == 1  # cuda holds a GPU
    cuda = RunConfig().with_overrides({"device": "cuda", "train.threads": 2})
    assert needs(cuda, 1, {"gpus_per_trial": 0.5, "cpus_per_trial": 3}) == (3, 0.5, None)
    assert needs(cuda, 1, {"memory_gb": 1.5}) == (2, 1, int(1.5 * GB))
    atari = RunConfig(dataset="breakout")
    assert needs(atari, 1) == (1, 0, int(ATARI_MEMORY_GB * GB))  # Atari's frames: memory by default
    assert needs(atari, 1, {"memory_gb": 2}).memory == 2 * GB
    problem = resources_problem(1, 0.5, {"CPU": 4.0, "GPU": 1.0, "memory": 4.0 * GB}, 8 * GB)
    assert "needs 1 CPU and 0.5 GPU and 8 GiB" in problem and "has 4 CPU and 1 GPU and 4 GiB" in problem
    assert resources_problem(1, 0.5, {"CPU": 4.0, "GPU": 1.0, "memory": 16.0 * GB}, 8 * GB) is None


@pytest.mark.parametrize("resources, message", [
    ({"gpus_per_trial": 1.5}, "above 1 it must be a whole number"),
    ({"gpus_per_trial": 0.123456}, "steps of 0.0001"),
    ({"gpus_per_trial": -1}, "greater than or equal to 0"),
    ({"cpus_per_trial": 0}, "greater than or equal to 1"),
    ({"memory_gb": 0}, "greater than 0"),
    ({"memory_gb": 1e300}, "less than or equal to 1000000"),
    ({"gpu_per_trial": 1}, "Extra inputs are not permitted"),
])
def test_resources_that_ray_cannot_give_are_refused_saying_why(resources, message):
    from pydantic import ValidationError

    from service.resources import Resources

    with pytest.raises(ValidationError, match=message):
        Resources.model_validate(resources)


def test_gpus_for_runs_told_to_train_on_the_cpu_are_refused():
    from service.resources import Resources

    share = Resources(gpus_per_trial=0.5)
    assert "config.device is 'cpu'" in share.device_problem({"device": "cpu"})
    assert share.device_problem({}) is None and share.device_problem({"device": "auto"}) is None
    assert Resources(gpus_per_trial=0).device_problem({"device": "cpu"}) is None
    none = Resources(gpus_per_trial=0).device_problem({"device": "cuda:1"})
    assert "config.device is 'cuda:1': the trial would be shown no GPU" in none


def test_the_services_gpus_per_run_is_checked_as_ray_counts_gpus(monkeypatch):
    from pydantic import ValidationError

    from service.core.config import Settings

    monkeypatch.setenv("CONDT_GPUS_PER_RUN", "0.25")
    assert Settings().gpus_per_run == 0.25
    monkeypatch.setenv("CONDT_GPUS_PER_RUN", "1.5")
    with pytest.raises(ValidationError, match="CONDT_GPUS_PER_RUN 1.5: above 1 it must be a whole"):
        Settings()


def test_the_transitions_import_no_ray_and_no_web_framework():
    import subprocess
    import sys

    code = ("import sys, service.transitions; "
            "bad = [m for m in ('ray', 'fastapi', 'mlflow') if m in sys.modules]; "
            "assert not bad, bad")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
