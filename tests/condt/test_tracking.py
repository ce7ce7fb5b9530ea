"""condt.tracking against a real `mlflow server` that goes away: a trial's points are kept while
it is down, written once it is back, none lost and none twice; logging never waits on it. And
what a trial adds for MLflow's UI, on the real SQLite store: its dataset as a training input,
system metrics (and none, said once, without psutil), the experiment's kind, and the policy as a
logged model that `mlflow.pytorch.load_model` gives back and that acts in the real Hopper."""

from __future__ import annotations

import sys
import time

import pytest
from mlflow_testing import Server, free_port

from condt.config import RunConfig


@pytest.fixture
def server(tmp_path, monkeypatch):
    s = Server(tmp_path / "m.db", tmp_path / "art")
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
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"http://127.0.0.1:{free_port()}")
    monkeypatch.setenv("CONDT_MLFLOW_WAIT_S", "1")
    from condt.tracking import MLflowRun

    with pytest.raises(RuntimeError, match=r"MLflow at http://127\.0\.0\.1:\d+ did not answer for 1 s"):
        MLflowRun(RunConfig(variant="dt", dataset="hopper-medium"), {"source": "test"}, key="k2")


# -- what a user of MLflow's UI sees of a trial: its dataset, system metrics, the model view, the
# -- policy as a logged model (real SQLite store, real gymnasium) ---------------------------------
QUICK = {"model.embed_dim": 32, "model.n_layer": 1, "model.context_length": 5, "train.steps": 20,
         "train.pretrain_steps": 0, "train.warmup_steps": 5, "train.log_every": 10,
         "train.batch_size": 16, "eval.episodes": 2, "eval.every": 0, "eval.max_steps": 40}


@pytest.fixture(scope="module")
def stored_dataset(condt_home):
    from small_datasets import rollout_dataset

    from condt.data.store import save_dataset

    ds = rollout_dataset(episodes=20)
    ds.source = "generated:test-rollouts"
    return save_dataset(ds)


@pytest.fixture(scope="module")
def finished_trial(stored_dataset, tmp_path_factory):
    from condt import experiment
    from condt.tracking import client

    prepared = experiment.prepare(RunConfig(variant="dt_rot", dataset="hopper-medium", seed=4)
                                  .with_overrides(QUICK))
    result = experiment.run(prepared, checkpoint_dir=tmp_path_factory.mktemp("trial"))
    return result, client().get_run(prepared.run_id)


def test_a_trial_logs_its_dataset_as_a_training_input_with_digest_and_profile(finished_trial,
                                                                               stored_dataset):
    import json

    from condt.data.registry import load_dataset
    from condt.mlflow_dataset import digest

    _, run = finished_trial
    [inp] = run.inputs.dataset_inputs
    ds = inp.dataset
    assert ds.name == "hopper-medium" and ds.digest == digest(load_dataset("hopper-medium"))
    assert len(ds.digest) == 10 and ds.source_type == "local"
    assert json.loads(ds.source)["uri"].endswith(f"datasets/{stored_dataset}")
    assert {t.key: t.value for t in inp.tags}["mlflow.data.context"] == "training"
    profile = json.loads(ds.profile)
    loaded = load_dataset("hopper-medium")
    assert profile["origin"] == "generated" and profile["minari_ids"] == [stored_dataset]
    assert (profile["transitions"], profile["episodes"]) == (loaded.num_transitions, loaded.num_episodes)
    assert profile["dataset_source"] == "generated:test-rollouts"
    schema = {c["name"]: c["tensor-spec"]["shape"] for c in json.loads(ds.schema)["mlflow_colspec"]}
    assert schema == {"observations": [-1, 11], "actions": [-1, 3], "rewards": [-1], "terminals": [-1]}


def test_the_digest_follows_the_data_not_its_name(hopper_small):
    import dataclasses

    from condt.mlflow_dataset import digest

    renamed = dataclasses.replace(hopper_small, name="walker2d-medium")
    assert digest(renamed) == digest(hopper_small)
    changed = dataclasses.replace(hopper_small, rewards=hopper_small.rewards + 1.0)
    assert digest(changed) != digest(hopper_small)


def test_a_trial_has_system_metrics_and_the_experiment_opens_in_the_training_view(finished_trial):
    from condt.tracking import EXPERIMENT, client

    _, run = finished_trial
    system = {k for k in run.data.metrics if k.startswith("system/")}
    assert {"system/cpu_utilization_percentage", "system/system_memory_usage_megabytes"} <= system
    exp = client().get_experiment_by_name(EXPERIMENT)
    assert exp.tags["mlflow.experimentKind"] == "custom_model_development"


def test_the_logged_policy_loads_with_mlflow_pytorch_and_acts_as_the_trial_evaluated(finished_trial):
    """The final evaluation's episodes again, from the logged model alone, in the real Hopper."""
    import mlflow.pytorch
    import numpy as np

    from condt.policy import Policy

    result, run = finished_trial
    assert {o.model_id for o in run.outputs.model_outputs}  # linked to the run as its output
    policy = mlflow.pytorch.load_model(f"runs:/{run.info.run_id}/policy")
    assert isinstance(policy, Policy) and policy.dataset == "hopper-medium"
    assert policy.inputs.bucket_edges is not None  # DT+Rot's buckets travel with it
    out = policy.rollout(episodes=2, max_steps=40)
    np.testing.assert_array_equal(out.returns, result.evals[-1]["returns"])
    one = policy.rollout(episodes=1, max_steps=40)
    assert one.lengths[0] >= 1 and np.isfinite(one.returns[0])
    from condt.tracking import client

    artifacts = {a.path for a in client().list_artifacts(run.info.run_id)}
    assert "checkpoint" in artifacts  # the plain checkpoint stays (a resume reads it)


def test_without_psutil_system_metrics_are_off_with_one_line_and_the_run_is_made(
        stored_dataset, monkeypatch, caplog):
    from condt import system_metrics
    from condt.tracking import MLflowRun, client

    monkeypatch.setitem(sys.modules, "psutil", None)  # `import psutil` raises ImportError
    monkeypatch.setattr(system_metrics, "_said_off", [])
    with caplog.at_level("WARNING", logger="condt.system_metrics"):
        runs = [MLflowRun(RunConfig(variant="dt", dataset="hopper-medium"), {"source": "test"})
                for _ in range(2)]
    for run in runs:
        assert run._system_metrics is None
        run.cancel()
        assert client().get_run(run.run_id).info.status == "KILLED"
    said = [r.getMessage() for r in caplog.records if "psutil" in r.getMessage()]
    assert said == ["system metrics are off: psutil is not installed (pip install psutil)"]
