"""The worker alone: a trial's lifecycle in-process (`TrialRunner`) and as a Ray actor."""

from __future__ import annotations

import os
import signal
import time

import pytest
from service_testing import LONG, TINY, assert_no_duplicate_points, lean, mlflow_client, wait_for

from condt import mlflow_names as names
from condt.config import RunConfig
from condt.records import TrialSpec
from condt.tracking import find_run
from worker.ray_backend import RayBackend, WorkerLost
from worker.trial import TrialRunner, trial_config


def _spec(tmp_path, key: str, variant: str = "dt", dataset: str = "hopper-medium",
          overrides=TINY, **extra) -> TrialSpec:
    cfg = RunConfig(variant=variant, dataset=dataset, seed=3).with_overrides(overrides)
    return TrialSpec(key=key, config=cfg, checkpoint_dir=str(tmp_path / key),
                     **extra)


def _until_done(runner: TrialRunner, timeout: float = 60):
    return wait_for(lambda: (s := runner.poll()).done and s, timeout, "the trial to end")


def _threads(pid: int) -> list[dict[str, int]]:
    """CPU time and niceness of each thread of a process, from /proc."""
    rows = []
    for tid in os.listdir(f"/proc/{pid}/task"):
        with open(f"/proc/{pid}/task/{tid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()  # after the command name, from field 3 on
        rows.append({"tid": int(tid), "cpu_ticks": int(fields[11]) + int(fields[12]),
                     "nice": int(fields[16])})
    return rows


def test_a_missing_dataset_fails_the_trial_with_the_way_to_get_it(stored_hopper, tmp_path):
    state = _until_done(TrialRunner(_spec(tmp_path, "w-missing", dataset="pen")))
    assert state.phase == "failed" and state.mlflow_run_id is None
    assert "condt data generate pen" in state.error
    assert "CONDT_EVAL_LANES" not in os.environ  # a trial's lanes are its config's, not the process's


def test_a_trial_evaluates_in_one_lane_unless_its_config_asks_for_more():
    auto = RunConfig(dataset="hopper-medium")
    assert auto.eval.lanes == "auto" and trial_config(auto).eval.lanes == 1
    assert trial_config(auto).with_overrides({"eval.lanes": "auto"}) == auto
    two = auto.with_overrides({"eval.lanes": 2})
    assert trial_config(two) is two


def test_a_cancelled_trial_checkpoints_and_a_new_attempt_finds_its_mlflow_run_by_key(stored_hopper,
                                                                                      tmp_path):
    key = f"w-resume-{time.time_ns()}"
    first = TrialRunner(_spec(tmp_path, key, overrides=LONG))
    wait_for(lambda: first.poll().step >= 50, 60, "50 steps")
    first.cancel()
    stopped = _until_done(first, 30)
    assert stopped.phase == "cancelled" and stopped.checkpoint_step == stopped.step
    assert stopped.step % LONG["train"]["log_every"] == 0  # stops at its next check
    run_id = stopped.mlflow_run_id
    assert mlflow_client().get_run(run_id).info.status == "KILLED"
    assert find_run(mlflow_client(), key) == run_id

    # no run id given: the key leads the new attempt back to the same MLflow run
    second = _until_done(TrialRunner(_spec(tmp_path, key, overrides=LONG)), 120)
    assert second.phase == "succeeded", second.error
    assert second.mlflow_run_id == run_id and second.resumed_from_step == stopped.step
    assert mlflow_client().get_run(run_id).info.status == "FINISHED"
    assert_no_duplicate_points(run_id)
    # what a restarted controller reads back from MLflow is the outcome the trial handed over
    from service import mlflow_reader

    recorded = mlflow_reader.read_record(run_id)
    got, want = recorded.outcome, second.outcome
    assert recorded.status == "FINISHED" and got is not None and want.eval_history
    assert (got.eval_history, got.normalized_history) == (want.eval_history, want.normalized_history)
    assert (got.total_seconds, got.dataset_source) == (want.total_seconds, want.dataset_source)
    assert (got.embeddings or {}).get("x") == (want.embeddings or {}).get("x")
    assert second.metrics["time/total_seconds"] == want.total_seconds
    # each attempt's start (its construction to its training loop), at the step it started from
    starts = mlflow_client().get_metric_history(run_id, names.TIME_START)
    assert sorted(m.step for m in starts) == [0, stopped.step]
    assert all(0 < m.value < 60 for m in starts)
    assert second.metrics[names.TIME_START] == max(starts, key=lambda m: m.step).value


def test_a_ray_actor_runs_the_trial_pinned_to_its_cpus_and_can_be_found_by_name(local_ray, stored_hopper,
                                                                                tmp_path):
    backend = RayBackend()
    backend.connect()  # joins the test's Ray; does not own it
    name = f"test-actor-{time.time_ns()}"
    handle = backend.submit(name, _spec(tmp_path, name, overrides=LONG, num_cpus=1), num_cpus=1)
    state = wait_for(lambda: (s := backend.poll(handle)) and s.step >= 20 and s, 90, "20 steps")
    assert state.torch_threads == 1 and state.phase == "running" and handle.node
    # what the estimate reads: one runner of the trial's shape is up
    assert backend.describe()["warm_runners"] == [{"shape": [1, 0.0, None], "count": 1}]
    # from the process Ray started for it to its training loop (it was submitted without a time)
    assert 0 < state.metrics[names.TIME_START] < 90 and names.TIME_QUEUED not in state.metrics
    # the trial yields the CPU to the controller: the thread that trains (the one that has used
    # the most CPU) runs at a lower priority than this process (Ray's worker niceness)
    busiest = max(_threads(state.pid), key=lambda t: t["cpu_ticks"])
    assert busiest["nice"] > os.getpriority(os.PRIO_PROCESS, 0), busiest
    assert name in backend.live_names()
    again = backend.attach(name)  # as the watchdog does: a fresh handle on the same runner
    assert again is not None
    assert wait_for(lambda: backend.poll(again), 10, "a poll through the attached handle").step >= 20
    # a restarted controller (a backend that knows nothing yet) finds the trial on its runner
    restarted = RayBackend(owner=backend.owner)
    assert name in restarted.live_names()
    found = restarted.attach(name)
    assert found is not None and found.runner == handle.runner and not found.ended
    assert wait_for(lambda: restarted.poll(found), 10, "a poll after the restart").step >= 20
    assert RayBackend(owner="another-controller").live_names().isdisjoint({name})

    os.kill(state.pid, signal.SIGKILL)
    with pytest.raises(WorkerLost):
        wait_for(lambda: backend.poll(handle), 30, "the loss to be noticed")
    wait_for(lambda: backend.attach(name) is None, 30, "the dead runner to be unnamed")
    backend.shutdown()
    assert local_ray.is_initialized()  # not ours to stop


def _runner_pids(ray, owner: str) -> dict[str, int]:
    """The live runners of `owner`, by name, with their processes' pids."""
    out = {}
    for name in ray.util.list_named_actors():
        if name.startswith(f"{owner}-runner-"):
            try:
                out[name] = ray.get(ray.get_actor(name).describe.remote(), timeout=30)["pid"]
            except Exception:  # noqa: BLE001 - exiting meanwhile
                pass
    return out


@pytest.mark.slow(reason="starts trial actors on the tests' shared Ray: four trials in two runner processes")
def test_a_runner_runs_the_next_trial_of_its_shape_in_its_warm_process_with_the_same_result(
        local_ray, stored_hopper, tmp_path):
    """Three trials one after another: DT, ConDT (another variant: pre-training, the contrastive
    loss), then DT again with the first one's config and seed. All three run in the first's
    process; the later ones start in seconds (the first paid for Python, the imports and the
    dataset), and the second DT trains to the first's numbers bit for bit: nothing a trial leaves
    in its process changes the next. A trial of another shape waiting behind a free runner takes
    that runner's reservation (the runner exits); a clean stop leaves no idle runner."""
    import ray

    owner = f"test-reuse-{time.time_ns()}"
    backend = RayBackend(owner=owner)
    backend.connect()
    wait_for(lambda: ray.available_resources().get("CPU", 0) >= 2, 120, "the shared Ray's CPUs to be free")
    states, handles = [], []
    for i, variant in enumerate(["dt", "condt", "dt"]):
        name = f"{owner}-t{i}"
        handle = backend.submit(name, _spec(tmp_path, name, variant=variant, num_cpus=1,
                                            submitted_at=time.time()), num_cpus=1)
        states.append(wait_for(lambda h=handle: (s := backend.poll(h)) is not None and s.done and s,
                               120, f"trial {i} to end"))
        handles.append(handle)
        backend.kill(handle)  # collected: released, the runner goes on
    first, between, second = states
    assert {s.phase for s in states} == {"succeeded"}, [s.error for s in states]
    assert len({h.runner for h in handles}) == 1 and len({s.pid for s in states}) == 1
    assert [s.process_trial for s in states] == [1, 2, 3]  # what pricing reads
    assert list(_runner_pids(ray, owner).values()) == [first.pid]
    assert names.LOSS_CONTRASTIVE in between.metrics  # the ConDT trial trained its contrastive loss there
    assert second.metrics[names.TIME_START] < 5
    assert second.metrics[names.TIME_START] < first.metrics[names.TIME_START]
    assert second.outcome.eval_history == first.outcome.eval_history
    assert {k: v for k, v in second.metrics.items() if k.startswith("loss/")} == \
        {k: v for k, v in first.metrics.items() if k.startswith("loss/")}

    # another shape (both CPUs): the free one-CPU runner gives its reservation back for it
    name = f"{owner}-wide"
    wide = backend.submit(name, _spec(tmp_path, name, num_cpus=2), num_cpus=2)
    state = wait_for(lambda: (s := backend.poll(wide)) is not None and s.done and s, 120, "the wide trial")
    assert state.phase == "succeeded" and state.pid != first.pid and state.torch_threads == 2
    assert state.process_trial == 1
    assert backend.warm_runners() == [{"shape": [2, 0.0, None], "count": 1}]  # the one-CPU one went
    backend.kill(wide)
    assert list(_runner_pids(ray, owner).values()) == [state.pid]
    backend.shutdown()  # a clean stop: the idle runner goes now, not after its idle time
    wait_for(lambda: not _runner_pids(ray, owner), 30, "the idle runner to stop")


@pytest.mark.slow(reason="starts trial actors on the tests' shared Ray: two runners, one after the other")
def test_an_idle_runner_gives_its_reservation_back_and_the_next_trial_gets_a_new_one(
        local_ray, stored_hopper, tmp_path):
    """A runner with nothing to run for `idle_s` ends itself (as Ray's kill does, so no driver
    is told of a worker dying of a system error); the next trial of its shape gets a new runner,
    in a new process, and counts as that process's first."""
    import ray

    owner = f"test-idle-{time.time_ns()}"
    backend = RayBackend(owner=owner, idle_s=2.0)
    backend.connect()
    wait_for(lambda: ray.available_resources().get("CPU", 0) >= 1, 120, "a free CPU on the shared Ray")
    states = []
    for i in range(2):
        name = f"{owner}-t{i}"
        handle = backend.submit(name, _spec(tmp_path, name, overrides=lean(TINY), num_cpus=1), num_cpus=1)
        states.append(wait_for(lambda h=handle: (s := backend.poll(h)) is not None and s.done and s,
                               120, f"trial {i} to end"))
        backend.kill(handle)
        if i == 0:  # released: the runner is idle from here
            wait_for(lambda: not any(n.startswith(f"{owner}-runner-") for n in ray.util.list_named_actors()),
                     30, "the idle runner to end")
    first, second = states
    assert first.phase == second.phase == "succeeded", (first.error, second.error)
    assert first.pid != second.pid and first.process_trial == second.process_trial == 1
    backend.shutdown()


@pytest.mark.slow(reason="starts three trial actors on the tests' shared Ray, one after the other")
def test_trials_sharing_a_gpu_start_together_and_record_the_device_their_reservation_gave(
        local_ray, stored_hopper, tmp_path):
    """Half of the shared Ray's GPU each (Ray counts it; whether torch can use it is this machine's
    business): both trials run at once, each records its reservation, the GPU id Ray gave it
    and the device 'auto' chose with its reason, against what torch reports. A trial that
    reserves none is shown no GPU, by Ray's switch the actor sets, and trains on the CPU."""
    import ray
    import torch
    from service_testing import lean

    backend = RayBackend()
    backend.connect()
    # both CPUs free first: an actor an earlier test left would start the second trial only
    # after the first had ended
    wait_for(lambda: ray.available_resources().get("CPU", 0) >= 2, 120, "the shared Ray's CPUs to be free")
    # trains until cancelled: a trial that could end on its own might end before a loaded
    # machine has started the other one
    endless = {**LONG["train"], "steps": 1_000_000}
    auto = {**lean(LONG), "train": endless, "device": "auto"}
    names = [f"test-gpu-{i}-{time.time_ns()}" for i in range(2)]
    handles = [backend.submit(n, _spec(tmp_path, n, overrides=auto), num_cpus=1, num_gpus=0.5) for n in names]

    def both_started():
        states = [backend.poll(h) for h in handles]
        return all(s is not None and s.runtime for s in states) and states

    shared = wait_for(both_started, 600, "both trials to start")
    assert all(s.phase == "running" and not s.done for s in shared), [  # at the same time
        (s.phase, s.step, s.error) for s in shared]
    cuda = torch.cuda.is_available()
    for state in shared:
        facts = state.runtime
        assert facts["gpus_reserved"] == 0.5 and facts["device"].startswith("cuda" if cuda else "cpu")
        assert facts["device_reason"].startswith("auto: the trial reserved 0.5 GPU; torch sees")
        assert "CUDA_VISIBLE_DEVICES '0'" in facts["device_reason"]
        assert ("the GPU stays idle" in facts["device_reason"]) is not cuda
    for h in handles:
        backend.cancel(h)
    for h in handles:
        wait_for(lambda h=h: (s := backend.poll(h)) is not None and s.done, 120, "the trial to stop")
        backend.kill(h)  # released: its runner waits for another trial of its shape

    name = f"test-no-gpu-{time.time_ns()}"
    handle = backend.submit(name, _spec(tmp_path, name, overrides=auto), num_cpus=1, num_gpus=0)
    state = wait_for(lambda: (s := backend.poll(handle)) and s.runtime and s, 600, "the trial to start")
    assert state.runtime["gpus_reserved"] == 0 and state.runtime["device"] == "cpu"
    assert state.runtime["device_reason"] == ("auto: the trial reserved no GPU (the cluster has none, or "
                                              "resources.gpus_per_trial is 0) (CUDA_VISIBLE_DEVICES '')")
    backend.cancel(handle)
    wait_for(lambda: (s := backend.poll(handle)) is not None and s.done, 120, "the trial to stop")
    backend.kill(handle)
    backend.shutdown()
