"""The cluster path under faults, on a real multi-node Ray cluster with an MLflow server: nothing
lost, nothing run twice, no duplicate MLflow run or point.

(1) the controller SIGKILLed mid-sweep and restarted: live trials are re-attached, not rerun;
(2) the node that hosts a running trial killed (its raylet and workers): the trial is resubmitted
    to the other node and resumes from its last checkpoint, redoing at most one interval;
(3) the MLflow server stopped for a while: trials keep training, their metrics are written when it
    is back, and the dashboard says MLflow is unreachable instead of failing;
(4) a trial on a node with a data home of its own, which cannot see the controller's: its
    checkpoint, t-SNE export and model are on the MLflow server, downloadable from it, and on
    neither data home.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import httpx
import pytest
import torch
from cluster_testing import wait_for
from mlflow.tracking import MlflowClient
from service_testing import TINY

pytestmark = pytest.mark.slow(
    reason="starts a Ray cluster of three or four nodes, an MLflow server, PostgreSQL and a "
    "controller process")

# a few tens of seconds of training on one CPU, checkpoints every 100 steps
TRIAL = {"model": {"embed_dim": 32, "n_layer": 1, "context_length": 5},
         "train": {"steps": 1500, "pretrain_steps": 0, "warmup_steps": 10, "log_every": 25,
                   "checkpoint_every": 100, "batch_size": 16},
         "contrastive": {"batch_size": 8, "num_buckets": 8},
         "eval": {"episodes": 1, "every": 0, "max_steps": 30, "export_embeddings": False}}
CHECKPOINT_EVERY = TRIAL["train"]["checkpoint_every"]


def _submit(cluster, seeds, name):
    r = cluster.post("/api/sweeps", {"name": name, "variants": ["dt"], "datasets": ["hopper-medium"],
                                     "seeds": seeds, "config": TRIAL})
    assert r.status_code == 201, r.text
    return r.json()["id"]


def _finished(cluster, sweep_id):
    sweep = cluster.get(f"/api/sweeps/{sweep_id}")
    return sweep if sweep["status"] in ("succeeded", "failed", "cancelled") else None


def _mlflow(cluster) -> MlflowClient:
    return MlflowClient(tracking_uri=cluster.env["MLFLOW_TRACKING_URI"])


def _assert_one_mlflow_run_each_without_duplicate_points(cluster, sweep):
    client = _mlflow(cluster)
    exp = client.get_experiment_by_name("condt")
    runs = client.search_runs([exp.experiment_id], f"tags.`condt.sweep_id` = '{sweep['id']}'",
                              max_results=100)
    assert len(runs) == len(sweep["runs"])  # one MLflow run per trial, whatever happened
    assert {r.info.run_id for r in runs} == {x["mlflow_run_id"] for x in sweep["runs"]}
    # the artifacts went through the server (its proxy), none beside the nodes' data home
    assert exp.artifact_location.startswith("mlflow-artifacts:/")
    assert not (cluster.home / "mlartifacts").exists()
    for run in runs:
        assert run.info.status == "FINISHED"
        assert "checkpoint" in {a.path for a in client.list_artifacts(run.info.run_id)}
        for key in run.data.metrics:
            steps = [m.step for m in client.get_metric_history(run.info.run_id, key)]
            assert len(steps) == len(set(steps)), f"{key}: duplicated steps {sorted(steps)}"
        losses = [m.step for m in client.get_metric_history(run.info.run_id, "loss/dt")]
        expected = set(range(TRIAL["train"]["log_every"], TRIAL["train"]["steps"] + 1,
                             TRIAL["train"]["log_every"]))
        assert expected <= set(losses), f"missing loss points: {sorted(expected - set(losses))[:10]}"


def test_the_controller_sigkilled_mid_sweep_reattaches_to_the_live_trials(cluster):
    sweep_id = _submit(cluster, [0, 1], "controller loss")
    wait_for(lambda: all(r["status"] == "running" and r["step"] >= 100
                         for r in cluster.get(f"/api/sweeps/{sweep_id}")["runs"]), 120,
             "both trials to train")
    cluster.kill_controller()
    time.sleep(3)  # the trials keep training on the cluster meanwhile
    cluster.start_controller()
    sweep = wait_for(lambda: _finished(cluster, sweep_id), 240, "the sweep to finish")
    assert sweep["status"] == "succeeded", [(r["status"], r["error"]) for r in sweep["runs"]]
    for run in sweep["runs"]:
        detail = cluster.get(f"/api/runs/{run['id']}")
        assert detail["attempts"] == 1, detail  # re-attached, never resubmitted
        assert detail["resumed_from_step"] == 0
    _assert_one_mlflow_run_each_without_duplicate_points(cluster, sweep)


def test_losing_the_node_of_a_running_trial_resumes_it_on_the_other_from_its_checkpoint(cluster):
    sweep_id = _submit(cluster, [2], "node loss")
    run_id = cluster.get(f"/api/sweeps/{sweep_id}")["runs"][0]["id"]
    detail = wait_for(lambda: (lambda d: d if d["status"] == "running" and d["step"] >= 3 * CHECKPOINT_EVERY
                               and d["worker"] and d["worker"].get("node") else None)(
        cluster.get(f"/api/runs/{run_id}")), 120, "the trial to pass three checkpoints")
    node_id = detail["worker"]["node"].split("/")[-1]
    assert cluster.raylet_of(node_id) is not None
    cluster.kill_node(node_id)
    t_loss = time.monotonic()
    # the step of the last poll before the loss (the scheduler polls every 0.3 s here), and the
    # last checkpoint the lost attempt wrote, under CONDT_CHECKPOINT_ROOT, where both nodes see it
    step_at_loss = cluster.get(f"/api/runs/{run_id}")["step"]
    (checkpoint,) = Path(cluster.env["CONDT_CHECKPOINT_ROOT"]).glob(f"*/run-{run_id}/checkpoint.pt")
    last_checkpoint = int(torch.load(checkpoint, weights_only=False)["step"])
    def back_where_it_was(d):  # the new attempt has reported from its node, past the lost step
        moved = d["worker"] and not d["worker"]["node"].split("/")[-1].startswith(node_id)
        return d if d["attempts"] == 2 and moved and d["step"] >= step_at_loss else None

    wait_for(lambda: back_where_it_was(cluster.get(f"/api/runs/{run_id}")), 300,
             "the resubmitted trial to get back to where it was")
    recovered_s = time.monotonic() - t_loss
    sweep = wait_for(lambda: _finished(cluster, sweep_id), 300, "the trial to finish elsewhere")
    assert sweep["status"] == "succeeded", [(r["status"], r["error"]) for r in sweep["runs"]]
    after = cluster.get(f"/api/runs/{run_id}")
    assert after["attempts"] == 2 and after["failures"] == 1
    assert not after["worker"]["node"].split("/")[-1].startswith(node_id)  # the surviving node
    resumed = after["resumed_from_step"]
    print(f"\nnode lost with its trial's newest checkpoint at step {last_checkpoint} (last poll: "
          f"step {step_at_loss}): resumed from step {resumed} on the other node, which reported "
          f"{recovered_s:.1f} s after the loss (checkpoint interval {CHECKPOINT_EVERY})")
    # resumed from the newest checkpoint, so what is redone is less than one interval
    assert resumed == last_checkpoint and resumed > 0 and resumed % CHECKPOINT_EVERY == 0
    assert resumed > step_at_loss - CHECKPOINT_EVERY
    _assert_one_mlflow_run_each_without_duplicate_points(cluster, sweep)
    cluster.start_node("c")  # give the cluster its second worker back for the next test
    wait_for(lambda: cluster.get("/api/health")["scheduler"]["ray"].get("resources", {}).get("CPU", 0) >= 2,
             60, "the replacement node")


def test_an_mlflow_outage_loses_nothing_and_the_dashboard_says_so(cluster):
    sweep_id = _submit(cluster, [3], "mlflow outage")
    run_id = cluster.get(f"/api/sweeps/{sweep_id}")["runs"][0]["id"]
    wait_for(lambda: cluster.get(f"/api/runs/{run_id}")["step"] >= 100, 120, "the trial to train")
    cluster.stop_mlflow()
    before = cluster.get(f"/api/runs/{run_id}")["step"]
    wait_for(lambda: cluster.get(f"/api/runs/{run_id}")["step"] >= before + 200, 120,
             "training to go on without MLflow")
    page = httpx.get(f"{cluster.base}/runs/{run_id}", timeout=30)
    assert page.status_code == 200 and "MLflow is unreachable" in page.text
    health = cluster.get("/api/health")
    assert health["status"] == "degraded" and "unreachable" in health["mlflow"]
    cluster.start_mlflow()
    sweep = wait_for(lambda: _finished(cluster, sweep_id), 300, "the trial to finish")
    assert sweep["status"] == "succeeded", [(r["status"], r["error"]) for r in sweep["runs"]]
    assert cluster.get(f"/api/runs/{run_id}")["attempts"] == 1  # it never stopped
    _assert_one_mlflow_run_each_without_duplicate_points(cluster, sweep)
    assert cluster.get("/api/health")["mlflow"] == "ok"


# what a tiny trial leaves on the MLflow server and, were its artifacts written to a local path,
# beside it: the run's files and its logged model's
RUN_FILES = {"checkpoint.pt", "embeddings.json", "eval_returns.json", "run_config.json", "MLmodel"}


def _in_folders_of(root: Path, ids: set[str]) -> list[Path]:
    """The files under `root` in a folder named by one of `ids` (the run's, its model's)."""
    return [p for p in root.rglob("*") if p.is_file() and ids & set(p.relative_to(root).parts)]


def _artifacts_beside(home: Path, ids: set[str], skip: Path) -> list[Path]:
    """The files under a data home (not under `skip`, the server's store) that look like a run's
    artifacts (a checkpoint is no sign: trials keep theirs in the home) or lie in a folder
    named by one of `ids`."""
    return [p for p in home.rglob("*") if p.is_file() and not p.is_relative_to(skip)
            and (p.name in RUN_FILES - {"checkpoint.pt"} or ids & set(p.relative_to(home).parts))]


def test_a_trial_on_a_node_with_its_own_data_home_logs_artifacts_the_server_serves(
        cluster, tmp_path_factory, tmp_path, monkeypatch):
    own = tmp_path_factory.mktemp("own_home")  # not under the controller's home, which it hides
    shutil.copytree(cluster.home / "datasets", own / "datasets")  # its own copy of the dataset
    hidden = cluster.start_own_home_node("own", own, resource="own_home")
    if not hidden:
        print("\nown-home node: no mount namespace here (not root?), so it could still see the "
              "controller's home; it has a home of its own all the same")
    key = f"own-home-{time.time_ns()}"
    config = {**TINY, "eval": {**TINY["eval"], "export_embeddings": True, "state_probe_size": 0}}
    t0 = time.monotonic()
    state = cluster.run_pinned_trial("own_home", key, config, own / "checkpoints" / key, timeout=240)
    print(f"\nthe own-home node's trial: {state['phase']} at step {state['step']} in "
          f"{time.monotonic() - t0:.0f} s")
    assert state["phase"] == "succeeded", state["error"]
    assert cluster.node_id("own").startswith(state["node"].split("/")[-1])  # it ran there
    assert state["embeddings"]
    # it trained from its own home: the dataset's cache and its checkpoint are there
    assert (own / "cache" / "datasets").is_dir()
    assert (own / "checkpoints" / key / "checkpoint.pt").is_file()

    client = _mlflow(cluster)
    run_id = state["mlflow_run_id"]
    run = client.get_run(run_id)
    assert run.info.status == "FINISHED"
    assert client.get_experiment(run.info.experiment_id).artifact_location.startswith("mlflow-artifacts:")
    assert run.info.artifact_uri.startswith("mlflow-artifacts:")
    (model,) = client.search_logged_models([run.info.experiment_id],
                                           filter_string=f"source_run_id = '{run_id}'")
    assert model.artifact_location.startswith("mlflow-artifacts:")

    # from this process, through the server: the checkpoint, the t-SNE export, the model
    out = tmp_path / "downloaded"
    out.mkdir()
    checkpoint = torch.load(client.download_artifacts(run_id, "checkpoint/checkpoint.pt", str(out)),
                            weights_only=False)
    assert checkpoint["step"] == state["step"]
    tsne = json.loads(Path(client.download_artifacts(run_id, "embeddings.json", str(out))).read_text())
    assert tsne["variant"] == "dt" and len(tsne["x"]) > 0
    monkeypatch.setenv("MLFLOW_TRACKING_URI", cluster.env["MLFLOW_TRACKING_URI"])
    import mlflow.pytorch

    policy = mlflow.pytorch.load_model(f"runs:/{run_id}/policy")
    assert sum(p.numel() for p in policy.model.parameters()) > 0

    # on the server's own store, and in neither data home (no local-path artifact location)
    ids = {run_id, model.model_id}
    server = cluster.home / "mlflow-server"
    stored = {p.name for p in _in_folders_of(server / "artifacts", ids)}
    assert RUN_FILES <= stored, stored
    for home in (own, cluster.home):
        assert not (home / "mlartifacts").exists(), home
        assert not _artifacts_beside(home, ids, skip=server), home
