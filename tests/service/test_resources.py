"""A sweep's `resources` on a real Ray (the session's, declared with one GPU: Ray counts it
without a device): fractions of the GPU let trials share it, a whole GPU each makes them take
turns; `device: auto` (the service's default) is resolved in the trial against the GPUs it
reserved and recorded with its reason, in the run and in MLflow (where torch cannot use the
declared GPU, as here, the trial trains on the CPU and says why); bad resources are refused at
submission."""

from __future__ import annotations

from datetime import datetime

import pytest
import torch
from service_testing import LONG, live_client, wait_for

from service.db import Database
from service.models import Sweep

GRID = {"variants": ["dt"], "datasets": ["hopper-medium"], "seeds": [0, 1]}
# two trials started together overlap for most of their training; no probes or exports, so the
# four trials stay short on a busy machine
STEPS = {**LONG, "train": {**LONG["train"], "steps": 100, "checkpoint_every": 50},
         "eval": {**LONG["eval"], "state_probe_size": 0, "export_embeddings": False}}


def _interval(run: dict) -> tuple[datetime, datetime]:
    return datetime.fromisoformat(run["started_at"]), datetime.fromisoformat(run["finished_at"])


def _finished(client, sweep_id: int) -> dict:
    seen: list = []

    def done():
        sweep = client.get(f"/api/sweeps/{sweep_id}").json()
        seen[:] = [(r["status"], r["step"], r["error"]) for r in sweep["runs"]]
        return sweep if sweep["status"] not in ("queued", "running") else None

    try:
        sweep = wait_for(done, 900, f"sweep {sweep_id} to finish")
    except AssertionError as exc:
        raise AssertionError(f"{exc}; its runs (status, step, error): {seen}") from None
    assert sweep["status"] == "succeeded", [(r["status"], r["error"]) for r in sweep["runs"]]
    return sweep


@pytest.mark.slow(reason="trains three sweeps on Ray, one of them a trial at a time")
def test_half_a_gpu_each_runs_two_trials_at_once_and_a_whole_one_each_runs_them_in_turn(
        tmp_path, local_ray, stored_hopper):
    assert local_ray.cluster_resources().get("GPU") == 1.0
    with live_client(tmp_path / "service.db") as client:
        ids = {}
        for gpus in (0.5, 1):
            r = client.post("/api/sweeps", json={**GRID, "config": STEPS,
                                                 "resources": {"gpus_per_trial": gpus, "cpus_per_trial": 1}})
            assert r.status_code == 201, r.text
            ids[gpus] = r.json()["id"]
            _finished(client, ids[gpus])  # one sweep at a time: the GPU is theirs alone
        shared = [_interval(r) for r in _finished(client, ids[0.5])["runs"]]
        turns = sorted(_interval(r) for r in _finished(client, ids[1])["runs"])
        (a0, a1), (b0, b1) = shared
        assert max(a0, b0) < min(a1, b1), shared  # both trained at the same time
        assert turns[0][1] <= turns[1][0], turns  # the second started after the first ended
        # each trial records what it reserved and where that left it: CUDA where torch sees the
        # GPU Ray gave it, else the CPU, saying why
        cuda = torch.cuda.is_available()
        for summary in _finished(client, ids[0.5])["runs"]:
            run = client.get(f"/api/runs/{summary['id']}").json()
            assert run["config"]["device"] == "auto"  # the service's default
            facts = run["worker"]["runtime"]
            assert facts["gpus_reserved"] == 0.5 and facts["device"] == ("cuda" if cuda else "cpu")
            assert "the trial reserved 0.5 GPU" in facts["device_reason"]
            assert "CUDA_VISIBLE_DEVICES '0'" in facts["device_reason"]  # Ray's id for its GPU
            if not cuda:
                assert "the GPU stays idle" in facts["device_reason"]
            tags = _mlflow_tags(run["mlflow_run_id"])
            assert tags["runtime.device"] == facts["device"]
            assert tags["runtime.device_reason"] == facts["device_reason"]
            assert tags["runtime.gpus_reserved"] == "0.5"
        # no GPU reserved: 'auto' trains on the CPU on any machine, shown no GPU by Ray's own
        # switch, which the trial's actor sets rather than leave to Ray's version
        r = client.post("/api/sweeps", json={**GRID, "seeds": [0], "config": STEPS,
                                             "resources": {"gpus_per_trial": 0, "cpus_per_trial": 1}})
        assert r.status_code == 201, r.text
        (summary,) = _finished(client, r.json()["id"])["runs"]
        facts = client.get(f"/api/runs/{summary['id']}").json()["worker"]["runtime"]
        assert facts["gpus_reserved"] == 0 and facts["device"] == "cpu"
        assert "reserved no GPU" in facts["device_reason"]
        assert facts["device_reason"].endswith("(CUDA_VISIBLE_DEVICES '')")


def _mlflow_tags(run_id: str) -> dict[str, str]:
    from condt.tracking import client

    return client().get_run(run_id).data.tags


def test_bad_resources_are_refused_at_submission_saying_what_to_change(tmp_path):
    with live_client(tmp_path / "service.db", scheduler=False) as client:
        r = client.post("/api/sweeps", json={**GRID, "config": {"device": "cpu"},
                                             "resources": {"gpus_per_trial": 0.5}})
        assert r.status_code == 422 and "set device to 'auto' or 'cuda'" in r.text, r.text
        r = client.post("/api/sweeps", json={**GRID, "resources": {"gpus_per_trial": 2.5}})
        assert r.status_code == 422 and "whole number of GPUs" in r.text, r.text
        r = client.post("/api/sweeps", json={**GRID, "resources": {"gpus_per_trial": 0.25,
                                                                   "memory_gb": 3}})
        assert r.status_code == 201, r.text
        sweep_id = r.json()["id"]
    db = Database(f"sqlite:///{tmp_path / 'service.db'}")  # stored with the sweep, as given
    with db.session() as s:
        assert s.get(Sweep, sweep_id).resources == {"gpus_per_trial": 0.25, "memory_gb": 3.0}
    db.dispose()
