"""A sweep's `resources` on a real Ray (the session's, declared with one GPU: Ray counts it
without a device): fractions of the GPU let trials share it, a whole GPU each makes them take
turns; `device: auto` (the service's default) is resolved in the trial and recorded; bad
resources are refused at submission."""

from __future__ import annotations

from datetime import datetime

import pytest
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


@pytest.mark.slow(reason="trains two sweeps on Ray, one of them a trial at a time")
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
        run = client.get(f"/api/runs/{_finished(client, ids[0.5])['runs'][0]['id']}").json()
        assert run["config"]["device"] == "auto"  # the service's default
        assert run["worker"]["runtime"]["device"] == "cpu"  # resolved in the trial: no CUDA here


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
