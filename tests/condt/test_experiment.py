"""One trial end to end through the Minari store, MLflow (real SQLite store) and the CLI."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from small_datasets import rollout_dataset

from condt.config import RunConfig

QUICK = {"model.embed_dim": 32, "model.n_layer": 1, "model.context_length": 5, "train.steps": 30,
         "train.pretrain_steps": 10, "train.warmup_steps": 5, "train.log_every": 5,
         "train.batch_size": 16, "contrastive.batch_size": 8, "contrastive.num_buckets": 8,
         "eval.episodes": 2, "eval.every": 15, "eval.max_steps": 50}

NAMED_METRICS = ["loss/dt", "loss/contrastive", "similarity/positive", "similarity/negative",
                 "eval/return_mean", "eval/return_std", "eval/normalized_mean",
                 "time/train_seconds", "time/eval_seconds", "time/total_seconds"]


@pytest.fixture(scope="module")
def stored_hopper(condt_home):
    from condt.data.store import save_dataset

    ds = rollout_dataset()
    ds.source = "generated:test-rollouts"
    return save_dataset(ds)


def _client():
    from mlflow.tracking import MlflowClient

    from condt.tracking import tracking_uri

    return MlflowClient(tracking_uri=tracking_uri())


def test_a_trial_is_one_finished_mlflow_run_with_the_named_metrics(stored_hopper):
    from condt import experiment

    cfg = RunConfig(variant="condt", dataset="hopper-medium", seed=3).with_overrides(QUICK)
    prepared = experiment.prepare(cfg)
    experiment.run(prepared)
    run_id = prepared.run_id
    run = _client().get_run(run_id)
    assert run.info.status == "FINISHED"
    tags = run.data.tags
    assert (tags["variant"], tags["dataset"], tags["seed"], tags["fidelity"]) == (
        "condt", "hopper-medium", "3", "paper")
    assert tags["dataset_source"] == "generated:test-rollouts"
    assert tags["git_sha"]
    assert run.data.params["train.lr"] == "0.0001" and run.data.params["model.embed_dim"] == "32"
    # what the config cannot say: whether the fused CPU kernels ran (other dropout masks for the
    # same seed without them), and the contrastive batch the data allowed
    from condt.models.fast import kernels

    assert tags["runtime.cpu_kernels"] == str(kernels.available()).lower()
    # where it trained and why (the config's default device is the CPU, on any machine)
    assert (tags["runtime.device"], tags["runtime.device_reason"]) == ("cpu", "device is 'cpu'")
    assert tags["runtime.contrastive_batch_size"] == "8"
    # and which linear kernel its precision ran on which CPU (`condt.models.fast.capability`)
    from condt.models.fast import capability

    cap = capability.probe()
    assert tags["runtime.linear_kernel"] == ("onednn_fused" if cap.fused_linear["float32"] else "plain")
    assert (tags["runtime.cpu"], tags["runtime.cpu_isa"]) == (cap.model, cap.isa)
    assert tags["runtime.bf16_native"] == str(cap.bf16_native).lower()
    if cap.fused_linear["float32"]:  # where the fp32 backward's g·W came from (AMD: oneDNN)
        assert tags["runtime.input_grad_kernel"] == ("onednn" if cap.onednn_input_grad else "aten_mm")
        assert tags["runtime.weight_grad_kernel"] == ("onednn" if cap.onednn_weight_grad else "aten_mm")
    for key in NAMED_METRICS:
        assert key in run.data.metrics, key
    evals = _client().get_metric_history(run_id, "eval/return_mean")
    assert [m.step for m in evals] == [25, 40]  # after 15 and 30 main steps (10 pre-training)
    artifacts = {a.path for a in _client().list_artifacts(run_id)}
    assert {"run_config.json", "eval_returns.json", "embeddings.json", "checkpoint"} <= artifacts
    local = _client().download_artifacts(run_id, "embeddings.json")
    emb = json.load(open(local))
    assert len(emb["x"]) == len(emb["buckets"]) > 0


def test_a_cancelled_trial_resumes_into_the_same_run_without_duplicate_points(stored_hopper, tmp_path):
    from condt import experiment
    from condt.train import TrainHooks, TrainingCancelled

    cfg = RunConfig(variant="dt", dataset="hopper-medium", seed=1).with_overrides(
        {**QUICK, "train.pretrain_steps": 0, "eval.every": 0})
    calls = {"n": 0}

    def stop_after_two_checks():
        calls["n"] += 1
        return calls["n"] >= 2

    with pytest.raises(TrainingCancelled):
        experiment.run(experiment.prepare(cfg), checkpoint_dir=tmp_path,
                       hooks=TrainHooks(should_stop=stop_after_two_checks))
    run = _client().search_runs([_client().get_experiment_by_name("condt").experiment_id],
                                "tags.seed = '1' and tags.variant = 'dt'")[0]
    assert run.info.status == "KILLED"
    prepared = experiment.prepare(cfg, mlflow_run_id=run.info.run_id)
    result, run_id = experiment.run(prepared, checkpoint_dir=tmp_path), prepared.run_id
    assert run_id == run.info.run_id and result.steps == 30
    steps = [m.step for m in _client().get_metric_history(run_id, "loss/dt")]
    assert steps == sorted(set(steps)) == [5, 10, 15, 20, 25, 30]
    assert _client().get_run(run_id).info.status == "FINISHED"


def _condt(*args, env_extra=None):
    env = {**os.environ, **(env_extra or {})}
    return subprocess.run([sys.executable, "-m", "condt.cli", *args], capture_output=True, text=True,
                          env=env, timeout=300)


def test_cli_train_reads_the_store_and_prints_a_json_summary(stored_hopper):
    sets = [f"--set={k}={v}" for k, v in QUICK.items() if not k.startswith(("eval.", "train.steps"))]
    out = _condt("train", "--variant", "dt_prod", "--dataset", "hopper-medium", "--seed", "0",
                 "--steps", "10", "--eval-episodes", "1", "--set", "eval.max_steps=20", *sets,
                 # the Fig. 4 export's t-SNE and the state probe would be most of its time
                 "--set", "eval.export_embeddings=false", "--set", "eval.state_probe_size=0",
                 "--json", "--no-mlflow")
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    assert summary["variant"] == "dt_prod" and summary["steps"] == 10
    assert summary["eval_return_mean"] is not None
    # the budget is said before training starts, on stderr (stdout stays one JSON object)
    assert ("condt train: dt_prod on hopper-medium (paper preset): 10 main steps (--steps); "
            "1 evaluation episodes every 10,000 main steps and at the end") in out.stderr


def test_the_budget_line_names_both_phases_of_the_paper_preset_and_their_flags(hopper_small):
    from condt.cli import budget_line
    from condt.experiment import resolve_config

    line = budget_line(resolve_config(RunConfig(variant="condt", dataset="hopper-medium"), hopper_small))
    assert line.startswith("condt on hopper-medium (paper preset): 100,000 pre-training steps "
                           "(--pretrain-steps), then 100,000 main steps (--steps); 100 evaluation "
                           "episodes every 10,000 main steps")


def test_cli_missing_dataset_names_the_ways_to_get_it():
    out = _condt("train", "--variant", "dt", "--dataset", "walker2d-medium-expert", "--no-mlflow")
    assert out.returncode == 2
    assert "condt data generate walker2d-medium-expert" in out.stderr


def test_cli_rejects_unknown_config_keys_with_the_allowed_ones():
    out = _condt("train", "--dataset", "hopper-medium", "--set", "train.lrx=1", "--no-mlflow")
    assert out.returncode == 2
    assert "unknown config key 'train.lrx'" in out.stderr and "warmup_steps" in out.stderr
