"""condt.tracking against a real `mlflow server` that goes away: a trial's points are kept while
it is down, written once it is back, none lost and none twice; logging never waits on it; a
trial's artifacts go through the server (`mlflow-artifacts:/`), so a client with another data
home reads them back. And what a trial adds for MLflow's UI, on the real SQLite store: its
dataset as a training input, system metrics (and none, said once, without psutil), the
experiment's kind, its commit, and the policy as a logged model that `mlflow.pytorch.load_model`
gives back and that acts in the real Hopper, and that `mlflow.pyfunc` serves: the DT context in,
the policy's own next action out."""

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


@pytest.mark.slow(reason="starts an mlflow server process and trains a trial against it")
def test_a_trials_artifacts_go_through_the_server_and_download_where_the_data_home_is_another(
        server, hopper_small, tmp_path, monkeypatch):
    import json

    import mlflow.pyfunc
    import mlflow.pytorch
    from mlflow.tracking import MlflowClient

    from condt import experiment
    from condt.tracking import EXPERIMENT

    trainer_home, reader_home = tmp_path / "trainer-home", tmp_path / "reader-home"
    monkeypatch.setenv("CONDT_HOME", str(trainer_home))  # not the server's folder, nor shared
    cfg = RunConfig(variant="condt", dataset="hopper-medium", seed=1).with_overrides(
        {**QUICK, "eval.episodes": 0, "eval.similarity_probe_size": 8})
    prepared = experiment.prepare(cfg, dataset=hopper_small)
    experiment.run(prepared, checkpoint_dir=tmp_path / "ckpt")
    c = MlflowClient(server.uri)
    assert c.get_experiment_by_name(EXPERIMENT).artifact_location.startswith("mlflow-artifacts:/")
    assert c.get_run(prepared.run_id).info.artifact_uri.startswith("mlflow-artifacts:/")
    assert not (trainer_home / "mlartifacts").exists()  # nothing written beside the trainer
    monkeypatch.setenv("CONDT_HOME", str(reader_home))  # a reader elsewhere gets all back
    out = tmp_path / "downloaded"
    out.mkdir()
    checkpoint = c.download_artifacts(prepared.run_id, "checkpoint/checkpoint.pt", str(out))
    import torch

    assert torch.load(checkpoint, weights_only=False)["step"] == 20
    tsne = json.loads(open(c.download_artifacts(prepared.run_id, "embeddings.json", str(out))).read())
    assert tsne["variant"] == "condt"
    policy = mlflow.pytorch.load_model(f"runs:/{prepared.run_id}/policy")
    served = mlflow.pyfunc.load_model(f"runs:/{prepared.run_id}/policy")
    context = _contexts(policy, batch=2, steps=3)
    assert (served.predict(context) == policy.act(**context)).all()
    stored = {p.name for p in (tmp_path / "art").rglob("*")}  # the server's own artifact folder
    assert {"checkpoint.pt", "embeddings.json", "MLmodel"} <= stored


def _contexts(policy, batch: int, steps: int, seed: int = 0) -> dict:
    """`batch` raw DT contexts of `steps` steps, as an environment and a rollout would give them."""
    import numpy as np

    rng = np.random.default_rng(seed)
    model = policy.model
    return {"states": rng.normal(size=(batch, steps, *model.state_shape)).astype(np.float32) * 2,
            "actions": rng.uniform(-1, 1, size=(batch, steps, model.act_dim)).astype(np.float32),
            "returns_to_go": rng.uniform(0, 3600, size=(batch, steps)).astype(np.float32),
            "timesteps": (np.arange(steps)[None, :] + rng.integers(0, 990, size=(batch, 1))).astype(np.int64)}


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


def test_the_logged_policy_serves_as_a_pyfunc_model_that_returns_the_policys_own_actions(finished_trial):
    """The DT context as arrays in (raw states and returns-to-go, longer than K), the next action
    out: what `Policy.act` and the network itself give for the normalised window."""
    import mlflow.models
    import mlflow.pyfunc
    import mlflow.pytorch
    import numpy as np
    import torch

    from condt.buckets import assign_buckets

    _, run = finished_trial
    uri = f"runs:/{run.info.run_id}/policy"
    sig = mlflow.models.get_model_info(uri).signature
    assert [s.name for s in sig.inputs.inputs] == ["states", "actions", "returns_to_go", "timesteps"]
    assert [tuple(s.shape) for s in sig.inputs.inputs] == [(-1, -1, 11), (-1, -1, 3), (-1, -1), (-1, -1)]
    assert [(s.name, tuple(s.shape)) for s in sig.outputs.inputs] == [("action", (-1, 3))]
    served, policy = mlflow.pyfunc.load_model(uri), mlflow.pytorch.load_model(uri)
    K = policy.inputs.context_length
    context = _contexts(policy, batch=4, steps=K + 3)  # longer than K: its last K steps count
    actions = served.predict(context)
    assert actions.shape == (4, 3) and actions.dtype == np.float32
    assert (actions == policy.act(**context)).all()
    inp, last = policy.inputs, {k: v[:, -K:] for k, v in context.items()}
    with torch.no_grad():  # the network itself, on the window normalised by hand
        own = policy(torch.as_tensor((last["states"] - inp.state_mean) / (inp.state_std + inp.state_eps)),
                     torch.as_tensor(last["actions"]),
                     torch.as_tensor(last["returns_to_go"].astype(np.float64) / inp.rtg_scale).float(),
                     torch.as_tensor(last["timesteps"]),
                     buckets=torch.as_tensor(assign_buckets(last["returns_to_go"], inp.bucket_edges)))
    np.testing.assert_allclose(actions, own.numpy(), rtol=1e-5, atol=1e-6)
    from mlflow.exceptions import MlflowException

    with pytest.raises(MlflowException, match=r"missing inputs \['actions', 'returns_to_go', 'timesteps'\]"):
        served.predict({"states": context["states"]})  # the signature says what is missing


@pytest.mark.slow(reason="starts `mlflow models serve`, a server process")
def test_mlflow_models_serve_answers_with_the_policys_actions(finished_trial, tmp_path):
    import json
    import os
    import signal
    import subprocess

    import httpx
    import mlflow.pytorch
    from mlflow_testing import BIN

    from condt.tracking import tracking_uri

    _, run = finished_trial
    uri = f"runs:/{run.info.run_id}/policy"
    policy = mlflow.pytorch.load_model(uri)
    context = _contexts(policy, batch=3, steps=4, seed=2)
    port = free_port()
    log = open(tmp_path / "serve.log", "w")
    proc = subprocess.Popen(
        [str(BIN / "mlflow"), "models", "serve", "-m", uri, "--env-manager", "local", "-h", "127.0.0.1",
         "-p", str(port), "-w", "1"],
        # MLflow starts `uvicorn` from PATH: the environment's own, as an activated venv has it
        env={**os.environ, "MLFLOW_TRACKING_URI": tracking_uri(),
             "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}"},
        stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        deadline = time.monotonic() + 240
        while True:
            try:
                if httpx.get(f"http://127.0.0.1:{port}/ping", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            log_text = (tmp_path / "serve.log").read_text()[-3000:]
            assert proc.poll() is None and time.monotonic() < deadline, log_text
            time.sleep(0.5)
        body = {"inputs": {k: v.tolist() for k, v in context.items()}}
        r = httpx.post(f"http://127.0.0.1:{port}/invocations", json=body, timeout=60)
        assert r.status_code == 200, r.text
        import numpy as np

        got = np.asarray(json.loads(r.text)["predictions"], dtype=np.float32)
        np.testing.assert_allclose(got, policy.act(**context), rtol=1e-6, atol=1e-6)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)


def test_a_trial_records_its_commit_as_our_tag_and_as_mlflows_own(finished_trial):
    from condt.tracking import git_sha

    _, run = finished_trial
    tags = run.data.tags
    assert tags["git_sha"] == git_sha()
    if git_sha() != "unknown":
        assert tags["mlflow.source.git.commit"] == tags["git_sha"]


def test_mlflows_system_metrics_monitor_does_what_condt_system_metrics_relies_on(stored_dataset):
    """The monitor is driven through its public methods (start, finish, collect/aggregate/publish,
    `monitors`, `mlflow_logger`): a run shorter than one interval gets one sample at its end, a
    resumed attempt continues the steps, and a stop that does not wait returns at once."""
    import threading

    from mlflow.system_metrics.system_metrics_monitor import SystemMetricsMonitor

    from condt import system_metrics
    from condt.tracking import MLflowRun, client, tracking_uri

    for name in ("start", "finish", "collect_metrics", "aggregate_metrics", "publish_metrics"):
        assert callable(getattr(SystemMetricsMonitor, name)), name
    run = MLflowRun(RunConfig(variant="dt", dataset="hopper-medium"), {"source": "test"})
    run._stop_system_metrics()
    steps = lambda: sorted(m.step for m in client().get_metric_history(  # noqa: E731
        run.run_id, "system/cpu_utilization_percentage"))
    assert steps() == [0]
    again = system_metrics.start(run.run_id, tracking_uri())
    assert again is not None and system_metrics.has_gpu_monitor(again._monitor) in (True, False)
    again.stop()
    assert steps() == [0, 1]  # resumed: the next step
    third = system_metrics.start(run.run_id, tracking_uri())
    t0 = time.monotonic()
    third.stop(wait=False)
    assert time.monotonic() - t0 < 1.0
    finishing = [t for t in threading.enumerate() if t.name == "system-metrics-finish"]
    for t in finishing:
        t.join(timeout=30)
    run.cancel()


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


def test_a_local_disk_fault_is_named_at_once_and_an_unreachable_server_is_waited_for():
    """A write that failed on this machine's disk is not MLflow being away: no wait, and the
    message says so. A refused connection is waited for (here: no time at all) and named."""
    import errno
    import time

    from condt import tracking

    def read_only():
        raise OSError(errno.EROFS, "Read-only file system", "/data/mlartifacts/x")

    def refused():
        raise ConnectionRefusedError(errno.ECONNREFUSED, "Connection refused")

    t0 = time.monotonic()
    local = "logging artifacts: OSError.*Read-only file system.*a local file, not MLflow"
    with pytest.raises(RuntimeError, match=local):
        tracking._patiently(read_only, "logging artifacts", wait_s=600)
    assert time.monotonic() - t0 < 1
    with pytest.raises(RuntimeError, match="did not answer.*ConnectionRefusedError"):
        tracking._patiently(refused, "logging metrics", wait_s=0)
