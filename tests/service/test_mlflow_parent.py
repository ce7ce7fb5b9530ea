"""A sweep's parent run in MLflow (service.mlflow_parent) against the real SQLite stores: made once,
found again after a controller restart, its payload and estimate logged, ended with the sweep's
results and the sweep's state, re-opened by a retry. No Ray: the runs' states are set directly."""

from __future__ import annotations

import csv
import io
import json

import pytest
from service_testing import TINY, mlflow_client

from service.mlflow_parent import SweepParents
from service.models import Run, utcnow


@pytest.fixture
def db(tmp_path, stored_hopper):
    from service.db import Database

    database = Database(f"sqlite:///{tmp_path / 'service.db'}")
    database.create_all()
    yield database
    database.dispose()


def _submit(db, **body) -> dict:
    from service.api.schemas.requests import SweepCreate
    from service.sweeps import submit_sweep

    with db.session() as s:
        return submit_sweep(s, SweepCreate.model_validate({"datasets": ["hopper-medium"], "seeds": [0],
                                                           "config": TINY, **body}))


def _parents_of(db, sweep_id: int) -> list:
    c = mlflow_client()
    exp = c.get_experiment_by_name("condt").experiment_id
    return c.search_runs([exp], f"tags.`condt.sweep_key` = '{db.instance_id}/{sweep_id}'")


def _set_status(db, statuses: dict[int, str]) -> None:
    with db.session() as s:
        for run_id, status in statuses.items():
            run = s.get(Run, run_id)
            run.status, run.finished_at = status, utcnow()
        s.commit()


def _artifact(run_id: str, path: str) -> str:
    with open(mlflow_client().download_artifacts(run_id, path)) as fh:
        return fh.read()


def test_a_sweep_has_one_parent_through_a_restart_ended_with_its_results_and_state(db):
    created = _submit(db, name="parent test", variants=["dt", "condt"])
    sweep_id, (first, second) = created["id"], [r["id"] for r in created["runs"]]
    parents = SweepParents(db)
    parents.tick()
    [parent] = _parents_of(db, sweep_id)
    parent_id = parent.info.run_id
    assert parent.info.status == "RUNNING" and parent.data.tags["condt.role"] == "sweep"
    assert parent.data.tags["mlflow.runName"] == f"sweep {sweep_id}: parent test"
    # the params and artifacts come on the next tick, after the tick's submissions
    assert not parent.data.params and "condt.sweep_artifacts" not in parent.data.tags
    parents.tick()
    parent = mlflow_client().get_run(parent_id)
    assert json.loads(parent.data.params["variants"]) == ["dt", "condt"]
    assert parent.data.params["config.train.steps"] == str(TINY["train"]["steps"])
    with db.session() as s:
        assert parents.child_tags(s.get(Run, first)) == {"mlflow.parentRunId": parent_id}
    payload = json.loads(_artifact(parent_id, "sweep/payload.json"))
    assert payload["variants"] == ["dt", "condt"] and payload["config"] == TINY
    from service.api.schemas.requests import SweepCreate

    SweepCreate.model_validate(payload)  # the body that would submit it again
    estimate = json.loads(_artifact(parent_id, "sweep/estimate.json"))
    assert estimate["runs"] == 2 and estimate["total_steps"] == 2 * TINY["train"]["steps"] + \
        TINY["train"]["pretrain_steps"]  # DT does not pre-train

    restarted = SweepParents(db)  # a controller restart: found by its tag, not made again
    restarted.tick()
    assert restarted.parents[sweep_id] == parent_id and len(_parents_of(db, sweep_id)) == 1
    with db.session() as s:
        assert restarted.child_tags(s.get(Run, second)) == {"mlflow.parentRunId": parent_id}

    _set_status(db, {first: "succeeded", second: "failed"})
    restarted.tick()
    ended = mlflow_client().get_run(parent_id)
    assert ended.info.status == "FAILED" and ended.data.tags["condt.sweep_status"] == "failed"
    rows = list(csv.DictReader(io.StringIO(_artifact(parent_id, "results/runs.csv"))))
    assert [(r["run_id"], r["variant"], r["status"]) for r in rows] == [
        (str(first), "dt", "succeeded"), (str(second), "condt", "failed")]
    assert json.loads(_artifact(parent_id, "results/sweep.json"))["status"] == "failed"

    _set_status(db, {second: "queued"})  # retried: the parent runs again until the sweep ends
    restarted.tick()
    assert mlflow_client().get_run(parent_id).info.status == "RUNNING"
    _set_status(db, {second: "succeeded"})
    restarted.tick()
    assert mlflow_client().get_run(parent_id).info.status == "FINISHED"
    assert json.loads(_artifact(parent_id, "results/sweep.json"))["status"] == "succeeded"
    assert len(_parents_of(db, sweep_id)) == 1


def test_a_cancelled_sweep_ends_its_parent_killed_and_a_search_tags_its_configurations(db):
    from service.sweeps import cancel_sweep

    created = _submit(db, variants=["dt"], search={"algorithm": "grid", "metric": "eval/return_mean",
                                                   "space": {"train.lr": {"grid": [1e-4, 3e-4]}}})
    sweep_id = created["id"]
    parents = SweepParents(db)
    parents.tick()
    with db.session() as s:
        runs = s.query(Run).filter(Run.sweep_id == sweep_id).order_by(Run.id).all()
        tags = [parents.child_tags(r) for r in runs]
    parent_id = parents.parents[sweep_id]
    assert tags == [{"mlflow.parentRunId": parent_id, "condt.config_index": str(i)} for i in (0, 1)]
    with db.session() as s:
        cancel_sweep(s, sweep_id)
    parents.tick()
    assert mlflow_client().get_run(parent_id).info.status == "KILLED"
    search = json.loads(_artifact(parent_id, "results/search.json"))
    assert len(search["configurations"]) == 2


def test_a_sweep_that_ended_before_it_was_seen_gets_no_parent(db):
    created = _submit(db, variants=["dt"], datasets=["walker2d-medium-expert"])  # not stored here
    assert [r["status"] for r in created["runs"]] == ["failed"]
    parents = SweepParents(db)
    parents.tick()
    assert _parents_of(db, created["id"]) == [] and created["id"] in parents.done


def test_a_trial_made_before_its_parent_is_tagged_its_child_when_the_sweep_ends(db):
    # as when MLflow could not be reached at the sweep's first tick: the trial was submitted, and
    # made its MLflow run, without the parent tag
    from condt import tracking

    created = _submit(db, variants=["dt"])
    sweep_id, run_id = created["id"], created["runs"][0]["id"]
    c = mlflow_client()
    orphan = c.create_run(tracking.experiment_id(c), tags={"variant": "dt"}).info.run_id
    with db.session() as s:
        s.get(Run, run_id).mlflow_run_id = orphan
        s.commit()
    parents = SweepParents(db)
    parents.tick()
    parent_id = parents.parents[sweep_id]
    assert "mlflow.parentRunId" not in c.get_run(orphan).data.tags  # not while the sweep runs
    _set_status(db, {run_id: "succeeded"})
    parents.tick()
    assert c.get_run(parent_id).info.status == "FINISHED"
    assert c.get_run(orphan).data.tags["mlflow.parentRunId"] == parent_id
