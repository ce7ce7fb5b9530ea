"""Sweeps submitted over HTTP run on real Ray and log to the real MLflow SQLite store."""

from __future__ import annotations

import os
import signal
import time

import pytest
from service_testing import (
    LONG,
    TINY,
    assert_no_duplicate_points,
    lean,
    live_client,
    mlflow_client,
    sweep_mlflow_runs,
    wait_for,
)

from condt import mlflow_names as names
from worker.ray_backend import RayBackend

pytestmark = pytest.mark.slow(reason="trains sweeps on Ray; cancels, kills, re-attaches trials (minutes)")
NAMED_METRICS = ["loss/dt", "similarity/positive", "similarity/negative", "eval/return_mean",
                 "eval/return_std", "eval/normalized_mean", "time/train_seconds", "time/eval_seconds",
                 "time/total_seconds"]


@pytest.fixture(scope="module")
def live(local_ray, stored_hopper, tmp_path_factory):
    with live_client(tmp_path_factory.mktemp("live") / "service.db") as client:
        yield client


@pytest.fixture(scope="module")
def missing_dataset_sweep(live):
    """Submitted early, so that it runs beside the first test's sweep."""
    r = live.post("/api/sweeps", json={"variants": ["dt"], "seeds": [5], "config": lean(TINY),
                                       "datasets": ["hopper-medium", "walker2d-medium-expert"]})
    assert r.status_code == 201
    return r.json()["id"]


def _sweep(client, sweep_id):
    return client.get(f"/api/sweeps/{sweep_id}").json()


def _finished(client, sweep_id):
    sweep = _sweep(client, sweep_id)
    return sweep if sweep["status"] in ("succeeded", "failed", "cancelled") else None


def _run(client, run_id):
    return client.get(f"/api/runs/{run_id}").json()


def test_a_sweep_over_http_runs_to_completion_with_finished_mlflow_runs_and_results(
        live, missing_dataset_sweep):
    r = live.post("/api/sweeps", json={"variants": ["dt", "condt"], "datasets": ["hopper-medium"],
                                       "seeds": [0, 1], "config": TINY})
    assert r.status_code == 201
    sweep_id = r.json()["id"]
    sweep = wait_for(lambda: _finished(live, sweep_id), 150, "the sweep to finish")
    assert sweep["status"] == "succeeded", [(x["status"], x["error"]) for x in sweep["runs"]]
    assert sweep["counts"]["succeeded"] == 4 and sweep["progress"] == 1.0

    runs = sweep_mlflow_runs(sweep_id, instance_filter=live.app.state.db.instance_id)
    assert len(runs) == 4 and {r.info.status for r in runs} == {"FINISHED"}
    for run in runs:
        expected = NAMED_METRICS + (["loss/contrastive"] if run.data.tags["variant"] == "condt" else [])
        assert set(expected) <= set(run.data.metrics), run.data.tags["variant"]
        assert run.data.tags["dataset_source"] == "generated:test-rollouts"
        assert_no_duplicate_points(run.info.run_id)

    row = sweep["runs"][2]  # condt, seed 0
    detail = _run(live, row["id"])
    assert detail["mlflow_run_id"] in {r.info.run_id for r in runs}
    assert detail["step"] == detail["total_steps"] == 80 and detail["config_resolved"]
    assert detail["config"]["train"]["lr"] == 1e-4  # the paper's preset, filled by the worker
    assert "eval/return_mean" in detail["latest_metrics"] and detail["attempts"] == 1
    assert detail["dataset_source"] == "generated:test-rollouts"
    assert "checkpoint.pt" in detail["checkpoint_files"]
    history = live.get(f"/api/runs/{row['id']}/metrics/eval/return_mean").json()
    assert [p["step"] for p in history] == [50, 80]
    assert set(live.get(f"/api/runs/{row['id']}/metrics").json()) >= set(NAMED_METRICS)
    assert len(live.get(f"/api/runs/{row['id']}/embeddings").json()["x"]) > 0
    # the state-information probe: at initialisation, after the 20 pre-training steps, at each
    # evaluation; served by the API and drawn on the run page
    probe = live.get(f"/api/runs/{row['id']}/metrics/{names.PROBE_STATE_R2}").json()
    assert [p["step"] for p in probe] == [0, 20, 50, 80] and all(-1 < p["value"] <= 1 for p in probe)
    assert {"probe/action_r2", "probe/return_r2"} <= set(live.get(f"/api/runs/{row['id']}/metrics").json())
    page = live.get(f"/runs/{row['id']}").text
    assert 'id="fig-probe"' in page and "State information in the tokens" in page
    assert live.get(f"/runs/{row['id']}/figures").json()["fig-probe"]["data"]
    ckpt = live.get(f"/api/runs/{row['id']}/files/checkpoint.pt")
    assert ckpt.status_code == 200 and len(ckpt.content) > 1000

    table = live.get(f"/api/results/gym?sweep_id={sweep_id}").json()
    cells = {(r["dataset"], r["variant"]): r for r in table["rows"]}
    for variant in ("dt", "condt"):
        cell = cells[("hopper-medium", variant)]
        assert cell["n"] == 2 and cell["mean"] is not None and cell["se"] is not None
        assert cell["paper_mean"] is not None
    assert cells[("hopper-medium", "condt")]["p_vs_dt"] is not None
    info = cells[("hopper-medium", "condt")]["state_information"]
    assert info["n"] == 2 and info["initial"] is not None and info["after_pretrain"] is not None
    assert cells[("hopper-medium", "condt")]["fidelity"] == "paper"
    verdict = next(v for v in table["verdicts"] if v["dataset"] == "hopper-medium")
    assert verdict["verdict"] in ("reproduced", "not reproduced", "inconclusive")
    assert table["sources"]["hopper-medium"] == ["generated:test-rollouts"]
    overhead = live.get(f"/api/results/overhead?sweep_id={sweep_id}").json()["rows"]
    assert any(r["variant"] == "dt" and r["dataset"] == "hopper-medium" and r["n"] == 2 for r in overhead)

    curves = live.get("/api/figures/similarity?dataset=hopper-medium").json()
    assert {c["variant"] for c in curves} >= {"dt", "condt"} and curves[0]["positive"]
    assert len(live.get("/api/figures/tsne?dataset=hopper-medium").json()) >= 4


def test_a_missing_dataset_fails_that_run_with_the_reason_and_the_others_go_on(
        live, missing_dataset_sweep):
    sweep = wait_for(lambda: _finished(live, missing_dataset_sweep), 120, "the sweep to finish")
    by_dataset = {run["dataset"]: run for run in sweep["runs"]}
    assert by_dataset["hopper-medium"]["status"] == "succeeded"
    failed = by_dataset["walker2d-medium-expert"]
    assert failed["status"] == "failed"
    assert "not available locally" in failed["error"]
    assert "condt data generate walker2d-medium-expert" in failed["error"]
    assert sweep["status"] == "failed"


def test_cancel_stops_the_ray_work_promptly_and_retry_resumes_into_the_same_mlflow_run(live, local_ray):
    r = live.post("/api/sweeps", json={"variants": ["dt"], "datasets": ["hopper-medium"],
                                       "seeds": [11], "config": lean(LONG)})
    sweep_id, run_id = r.json()["id"], r.json()["runs"][0]["id"]
    wait_for(lambda: _run(live, run_id)["step"] >= 60, 90, "the run to train 60 steps")
    mlflow_id = _run(live, run_id)["mlflow_run_id"]
    t0 = time.monotonic()
    cancelled = live.post(f"/api/sweeps/{sweep_id}/cancel").json()
    assert cancelled["runs"][0]["status"] == "cancelled"
    # the trial stops at its next check, checkpoints and closes its MLflow run as KILLED
    wait_for(lambda: mlflow_client().get_run(mlflow_id).info.status == "KILLED", 30, "MLflow KILLED")
    stop_s = time.monotonic() - t0
    assert stop_s < 10, f"cancel took {stop_s:.1f} s"
    stopped_at = _run(live, run_id)["step"]
    assert 60 <= stopped_at < 600

    assert live.post(f"/api/runs/{run_id}/retry").json()["status"] == "queued"
    done = wait_for(lambda: _run(live, run_id)["status"] in ("succeeded", "failed") and _run(live, run_id),
                    120, "the retried run to finish")
    assert done["status"] == "succeeded", done["error"]
    assert done["mlflow_run_id"] == mlflow_id and done["attempts"] == 2
    assert done["resumed_from_step"] >= 60  # from the checkpoint written when it stopped
    assert mlflow_client().get_run(mlflow_id).info.status == "FINISHED"
    assert_no_duplicate_points(mlflow_id)
    steps = [m.step for m in mlflow_client().get_metric_history(mlflow_id, "loss/dt")]
    assert steps == list(range(10, 601, 10))


def test_a_killed_worker_is_resubmitted_and_resumes_from_its_checkpoint(live):
    r = live.post("/api/sweeps", json={"variants": ["dt"], "datasets": ["hopper-medium"],
                                       "seeds": [12], "config": lean(LONG)})
    run_id = r.json()["runs"][0]["id"]
    run = wait_for(lambda: (x := _run(live, run_id))["step"] >= 60 and x, 90, "60 steps")
    os.kill(run["worker"]["pid"], signal.SIGKILL)  # the trial's Ray worker process dies mid-run
    done = wait_for(lambda: (x := _run(live, run_id))["status"] in ("succeeded", "failed") and x,
                    120, "the run to finish after the kill")
    assert done["status"] == "succeeded", done["error"]
    assert done["attempts"] == 2 and done["failures"] == 1
    assert done["resumed_from_step"] >= 20 and done["resumed_from_step"] % 20 == 0  # a checkpoint
    assert done["worker"]["pid"] != run["worker"]["pid"]
    assert len(sweep_mlflow_runs(r.json()["id"], instance_filter=live.app.state.db.instance_id)) == 1
    assert_no_duplicate_points(done["mlflow_run_id"])


def test_a_restarted_controller_reattaches_to_a_trial_that_kept_running(local_ray, stored_hopper,
                                                                        tmp_path):
    """On a persistent Ray cluster the runners outlive the controller: the next controller finds
    the live trial on its runner by name and follows it; nothing is resubmitted."""
    db = tmp_path / "reattach.db"
    with live_client(db) as first:  # its Ray is the test's: stopping it leaves the actors running
        r = first.post("/api/sweeps", json={"variants": ["dt"], "datasets": ["hopper-medium"],
                                            "seeds": [21], "config": lean(LONG)})
        run_id = r.json()["runs"][0]["id"]
        actor = wait_for(lambda: (x := _run(first, run_id))["step"] >= 20 and x["worker"]["actor"],
                         90, "20 steps")
        owner = f"condt-{first.app.state.db.instance_id}"  # its runners' names start so
    # still training on its runner, nobody watching: a backend of the same instance finds it
    assert actor in RayBackend(owner=owner).live_names()

    with live_client(db) as second:
        done = wait_for(lambda: (x := _run(second, run_id))["status"] in ("succeeded", "failed") and x,
                        120, "the run to finish under the second controller")
    assert done["status"] == "succeeded", done["error"]
    assert done["attempts"] == 1 and done["worker"]["actor"] == actor  # the same actor throughout
    assert done["resumed_from_step"] == 0
    assert_no_duplicate_points(done["mlflow_run_id"])


def test_a_trial_whose_polls_never_come_back_is_taken_from_mlflow_once_it_has_ended(
        local_ray, stored_hopper, tmp_path, monkeypatch, caplog):
    """Under heavy load the answers to a new actor's polls have been seen not to come back while
    the trial trained and ended in MLflow, until the controller restarted. Here every answer is
    lost on purpose (the poll is sent and never collected): the run still ends, from its MLflow
    run, within `poll_stall_s` of the trial's end, with its outcome and once."""
    from worker import ray_backend

    real_poll = ray_backend.RayBackend.poll

    def answers_lost(self, handle):
        if handle.runner is None or handle.start_ref is not None:
            real_poll(self, handle)  # waiting for its runner, or being handed to it
        elif handle.poll_ref is None:
            handle.poll_ref = handle.actor.poll.remote(handle.name)
            handle.poll_sent_at = time.monotonic()
        return None

    monkeypatch.setattr(ray_backend.RayBackend, "poll", answers_lost)
    caplog.set_level("WARNING", logger="condt.service.scheduler")
    with live_client(tmp_path / "stall.db", CONDT_POLL_STALL_S="2") as client:
        r = client.post("/api/sweeps", json={"variants": ["dt"], "datasets": ["hopper-medium"],
                                             "seeds": [31], "config": lean(TINY)})
        run_id = r.json()["runs"][0]["id"]
        done = wait_for(lambda: (x := _run(client, run_id))["status"] in ("succeeded", "failed") and x,
                        240, "the run to end although no poll ever came back")
    assert done["status"] == "succeeded", done["error"]
    assert done["attempts"] == 1 and done["mlflow_run_id"]
    assert done["latest_metrics"]["eval/return_mean"] is not None
    assert any("has not answered a poll" in m and "taken from there" in m for m in caplog.messages)
    assert_no_duplicate_points(done["mlflow_run_id"])
