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
    assert needs(cfg, 1) == (4, 1) and needs(RunConfig(), 2) == (2, 0)
    assert resources_problem(1, 0, {}) is None  # not known yet: try
    assert resources_problem(2, 0, {"CPU": 2.0}) is None
    problem = resources_problem(4, 1, {"CPU": 2.0})
    assert "needs 4 CPU and 1 GPU" in problem and "has 2 CPU and 0 GPU" in problem


def test_the_transitions_import_no_ray_and_no_web_framework():
    import subprocess
    import sys

    code = ("import sys, service.transitions; "
            "bad = [m for m in ('ray', 'fastapi', 'mlflow') if m in sys.modules]; "
            "assert not bad, bad")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
