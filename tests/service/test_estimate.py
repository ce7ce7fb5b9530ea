"""POST /api/sweeps?dry_run=true: the sweep priced with this machine's measured step rates, and
nothing stored. The rates are measured by a real child process running the trainer. Every test
has a rate book of its own (`rates_file`): what one measured is not another's, in any order. The
answers are read through the estimate's model (`SweepEstimate`), as `condt sweep` reads them."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from service_testing import TINY, live_client, settings_env, wait_for

from condt.config import RunConfig
from service.estimate import SweepEstimate

GOOD = {"variants": ["dt", "condt"], "datasets": ["hopper-medium"], "seeds": [0, 1], "config": TINY}


@pytest.fixture(scope="module")
def api(tmp_path_factory, stored_hopper):
    with live_client(tmp_path_factory.mktemp("estimate") / "service.db", scheduler=False,
                     CONDT_API_TOKEN="sesame") as client:
        client.headers["Authorization"] = "Bearer sesame"
        yield client


@pytest.fixture(autouse=True)
def rates_file(tmp_path):
    """This test's own rate book (`CONDT_STEP_RATES_FILE`), empty at its start."""
    path = tmp_path / "step_rates.json"
    with settings_env(CONDT_STEP_RATES_FILE=str(path)):
        yield path


def _estimate(api, body=GOOD) -> SweepEstimate:
    response = api.post("/api/sweeps?dry_run=true", json=body)
    assert response.status_code == 200, response.text
    return SweepEstimate.model_validate(response.json())


def _measured(api, body=GOOD) -> SweepEstimate:
    return wait_for(lambda: (lambda e: None if e.measuring else e)(_estimate(api, body)), 180,
                    "the step rates to be measured", interval=1.0)


def test_a_dry_run_counts_the_grid_measures_once_and_stores_nothing(api, rates_file):
    first = _estimate(api)
    assert first.runs == first.runnable == 4
    # 60 main steps each, and 20 pre-training steps for the two ConDT runs
    assert first.total_steps == 4 * 60 + 2 * 20
    assert first.eval_episodes == 4 * 2 * 2  # 2 episodes at main steps 30 and 60
    assert first.measuring and (first.kinds, first.kinds_measured) == (2, 0)
    assert first.measuring_any  # what a sweep's trials started now would share the cores with
    est = _measured(api)
    wait_for(lambda: not _estimate(api).measuring_any, 30, "the measurement's children to exit")
    assert (est.kinds, est.kinds_measured) == (2, 2)
    assert est.wall_seconds > 0 and est.cpu_hours > 0 and est.slots >= 1
    assert [r.variant for r in est.per_run] == ["dt", "dt", "condt", "condt"]
    assert all(r.parts.main > 0 and r.parts.start > 0 for r in est.per_run)
    assert all(r.parts.pretrain > 0 for r in est.per_run if r.variant == "condt")
    # four runs on the slots the cluster has: the wall time is at most the runs end to end
    assert est.wall_seconds <= sum(r.seconds for r in est.per_run) + 1e-6
    rates = json.loads(rates_file.read_text())
    (kinds,) = rates.values()
    assert len(kinds) == 2  # dt and condt; the seeds share them
    assert api.get("/api/sweeps").json() == []  # nothing was submitted
    # measured once: a second dry run answers from the stored rates
    again = _estimate(api)
    assert not again.measuring and again.wall_seconds == est.wall_seconds


@pytest.mark.slow(reason="measures the step rates of two budgets' kinds (20 s)")
def test_a_longer_budget_costs_more_and_a_missing_dataset_is_priced_with_a_warning(api):
    base = _measured(api)
    longer = _estimate(api, {**GOOD, "config": {**TINY, "train": {**TINY["train"], "steps": 600}}})
    assert longer.wall_seconds > base.wall_seconds
    walker = {**GOOD, "datasets": ["hopper-medium", "walker2d-medium"]}
    assert _estimate(api, walker).measuring  # walker2d's kinds are new: they are being measured
    meanwhile = _estimate(api)  # hopper's are stored: priced at once, and warned about the sharing
    assert not meanwhile.measuring and meanwhile.measuring_any
    assert any("another dry run's kinds are being measured" in p for p in meanwhile.problems)
    est = _measured(api, walker)
    assert est.runs == 8 and est.runnable == 4
    assert [p for p in est.problems if "walker2d-medium is not on this machine" in p
            and "condt data info" in p] != []
    assert len([p for p in est.problems if "is not on this machine" in p]) == 1  # said once
    assert est.wall_seconds > base.wall_seconds


def test_a_dry_run_validates_like_a_submission_and_needs_the_token(api):
    bad = api.post("/api/sweeps?dry_run=true", json={**GOOD, "variants": ["dt", "nope"]})
    assert bad.status_code == 422 and "variants" in bad.text
    anonymous = api.post("/api/sweeps?dry_run=true", json=GOOD, headers={"Authorization": ""})
    assert anonymous.status_code == 401


def test_a_two_dataset_two_configuration_search_is_estimated_in_the_order_it_is_submitted(
        tmp_path, stored_hopper):
    """The estimate lays out the runs on the slots in the order the submission makes them (and
    the scheduler starts them): configuration, then dataset, then variant, then seed."""
    from service import sweeps
    from service.api.schemas.requests import SweepCreate
    from service.db import Database
    from service.estimate import priced_plan

    payload = SweepCreate.model_validate({
        **GOOD, "datasets": ["hopper-medium", "walker2d-medium"],
        "search": {"algorithm": "grid", "space": {"train.lr": {"grid": [1e-3, 3e-4]}}}})
    planned, problems = priced_plan(payload)
    assert problems == []  # a grid search is priced as it runs
    priced = [(p.config_index, p.params, p.dataset, p.variant, p.seed) for p in planned]
    db = Database(f"sqlite:///{tmp_path / 'service.db'}")
    db.create_all()
    try:
        with db.session() as s:
            created = sweeps.submit_sweep(s, payload)
            detail = sweeps.get_sweep(s, created["id"])
    finally:
        db.dispose()
    submitted = [(r["config_index"], r["params"], r["dataset"], r["variant"], r["seed"])
                 for r in detail["runs"]]  # in id order: the order they were made
    assert priced == submitted and len(priced) == 2 * 2 * 2 * 2
    # configuration first: both datasets of configuration 0 come before configuration 1
    assert [(c, d) for c, _, d, _, _ in priced[::4]] == [
        (0, "hopper-medium"), (0, "walker2d-medium"), (1, "hopper-medium"), (1, "walker2d-medium")]


def _stored_kind(book, kind, **rates):
    """Store `kind` in `book` as the measurement child does: its rates, group and FLOPs."""
    from condt.throughput import machine_id

    entry = {"pretrain_step_s": 0.0, "main_step_s": 0.1, "eval_step_s": 0.001, "probe_s": 0.01,
             "export_s": 1.0, "load_s": 1.0, "transitions": 600, "measured_at": 0.0,
             "machine": machine_id(), **rates, "group": kind.group, "flops": kind.flops, "seconds": 5.0}
    book.store(kind.key, entry)
    return kind.key


@pytest.fixture()
def priced(tmp_path, stored_hopper):
    """A database, this test's rate book and the planned runs of GOOD, priced without measuring."""
    from service.api.schemas.requests import SweepCreate
    from service.db import Database
    from service.estimate import rate_book
    from service.estimate.datasets import Datasets
    from service.estimate.runs import resolve_runs

    db = Database(f"sqlite:///{tmp_path / 'service.db'}")
    db.create_all()
    payload = SweepCreate.model_validate(GOOD)
    plan = resolve_runs(payload, 1, Datasets())
    try:
        yield db, payload, plan.runs, rate_book()
    finally:
        db.dispose()


def test_a_kind_not_measured_yet_is_priced_provisionally_from_its_group(priced):
    from service.estimate import estimate_sweep

    db, payload, planned, book = priced
    dt = next(p for p in planned if p.config.variant == "dt")
    condt = next(p for p in planned if p.config.variant == "condt")
    with db.session() as s:
        assert estimate_sweep(s, payload, measure=False).wall_seconds is None  # nothing measured
        _stored_kind(book, dt.kind)
        est = estimate_sweep(s, payload, measure=False)
    assert (est.kinds, est.kinds_measured, est.kinds_provisional) == (2, 1, 1)
    assert est.provisional and est.wall_seconds > 0
    assert [r.provisional for r in est.per_run] == [False, False, True, True]
    assert all(r.parts.pretrain > 0 for r in est.per_run if r.variant == "condt")
    assert any("priced provisionally" in p for p in est.problems)
    # its own measurement replaces the provisional price
    _stored_kind(book, condt.kind, main_step_s=0.3, pretrain_step_s=0.05)
    with db.session() as s:
        final = estimate_sweep(s, payload, measure=False)
    assert not final.provisional and final.kinds_measured == 2
    assert final.per_run[2].parts.main == pytest.approx(0.3 * condt.config.train.steps, rel=1e-3)


def test_finished_runs_calibrate_the_price_by_their_wall_time_over_its_prediction(priced):
    """A run that took twice what the rates predict doubles the next estimate (the median of the
    machine's recent runs), and the estimate says so."""
    from service.estimate import ACTOR_START_S, WARM_START_S, estimate_sweep

    db, payload, planned, book = priced
    for p in planned[::2]:
        _stored_kind(book, p.kind, pretrain_step_s=0.01)
    with db.session() as s:
        before = estimate_sweep(s, payload, measure=False)
        assert before.calibration.model_dump() == {"factor": 1.0, "runs": 0}
        _finish_as_priced(s, payload, before, 2.0)
        after = estimate_sweep(s, payload, measure=False)
    assert after.calibration.model_dump() == {"factor": pytest.approx(2.0, rel=1e-2), "runs": 4}  # rounded
    assert after.wall_seconds == pytest.approx(2 * before.wall_seconds, rel=1e-2)
    assert any("multiplied by 2" in p for p in after.problems)
    assert len(book.calibration_ratios()) == 4  # kept in the rate book
    assert before.per_run[0].parts.start >= ACTOR_START_S  # a new runner's process
    assert before.slots < len(before.per_run)  # then the later runs find a warm one
    assert before.per_run[before.slots].parts.start == pytest.approx(WARM_START_S)  # no load again
    from service.estimate import calibration

    with pytest.MonkeyPatch.context() as mp, db.session() as s:  # only the recent runs are kept
        mp.setattr(calibration, "CALIBRATION_RUNS", 2)
        assert estimate_sweep(s, payload, measure=False).calibration.runs == 2
    assert len(book.calibration_ratios()) == 2


def test_a_run_that_finds_a_runner_of_its_shape_up_is_priced_with_a_warm_start(priced):
    """The scheduler publishes the runners that are up by shape (`RayBackend.warm_runners`): a
    slot's first run that will take one is priced with the warm start, not a new process's, and
    the estimate says why; a runner of another shape changes nothing."""
    from service.estimate import ACTOR_START_S, WARM_START_S, estimate_sweep

    db, payload, planned, book = priced
    for p in planned[::2]:
        _stored_kind(book, p.kind, pretrain_step_s=0.01)
    cluster = {"resources": {"CPU": 2.0}}
    one_up = {**cluster, "warm_runners": [{"shape": [1, 0.0, None], "count": 1}]}
    other = {**cluster, "warm_runners": [{"shape": [2, 0.0, None], "count": 3}]}
    with db.session() as s:
        cold, warm, unlike = (estimate_sweep(s, payload, c, measure=False) for c in (cluster, one_up, other))
    assert cold.slots == warm.slots == 2
    starts = [r.parts.start for r in warm.per_run]
    assert starts[0] == pytest.approx(WARM_START_S) and starts[1] >= ACTOR_START_S  # one runner up
    assert starts[2:] == pytest.approx([r.parts.start for r in cold.per_run[2:]])
    assert warm.wall_seconds < cold.wall_seconds
    assert any("1 of the first 2 runs are priced as starting in a runner that is up" in p
               for p in warm.problems)
    assert unlike.per_run == cold.per_run and unlike.problems == cold.problems


def _finish_as_priced(session, payload, est: SweepEstimate, times: float) -> None:
    """Submit `payload` and finish its runs, each in `times` the seconds `est` priced it at."""
    from datetime import timedelta

    from service import sweeps
    from service.models import Run

    sweeps.submit_sweep(session, payload)
    runs = session.query(Run).order_by(Run.id).all()
    for i, (run, row) in enumerate(zip(runs, est.per_run, strict=True)):
        run.status, run.attempts = "succeeded", 1
        run.worker = {"process_trial": 1 if i < est.slots else 2}  # as the scheduler records it
        run.started_at = run.created_at
        run.finished_at = run.created_at + timedelta(seconds=times * row.seconds)
    session.commit()


def test_each_dataset_is_looked_up_once_per_estimate(priced, monkeypatch):
    """The catalog entry and the facts of each dataset, the sweep's and its calibration's finished
    runs', are looked up once and passed along: not again per run, kind or stored entry."""
    from condt.data import catalog
    from service.api.schemas.requests import SweepCreate
    from service.estimate import datasets, estimate_sweep

    db, payload, planned, book = priced
    for p in planned[::2]:
        _stored_kind(book, p.kind)
    with db.session() as s:
        _finish_as_priced(s, payload, estimate_sweep(s, payload, measure=False), 1.5)
    calls = []
    spec, facts = datasets.get_spec, datasets.dataset_facts_or_problem
    monkeypatch.setattr(datasets, "get_spec", lambda name: calls.append(("spec", name)) or spec(name))
    monkeypatch.setattr(datasets, "dataset_facts_or_problem",
                        lambda name: calls.append(("facts", name)) or facts(name))
    monkeypatch.setattr(catalog, "get_spec", lambda name: pytest.fail(f"{name} looked up again"))
    walker = SweepCreate.model_validate({**GOOD, "datasets": ["hopper-medium", "walker2d-medium"]})
    with db.session() as s:
        est = estimate_sweep(s, walker, measure=False)
    assert est.calibration.runs == 4 and est.runs == 8
    assert sorted(calls) == [("facts", "hopper-medium"), ("facts", "walker2d-medium"),
                             ("spec", "hopper-medium"), ("spec", "walker2d-medium")]


def test_the_client_prints_the_estimate_it_reads_through_the_model(api, priced, tmp_path, monkeypatch,
                                                                   capsys):
    """`condt sweep submit --dry-run` parses the dry run's JSON with `SweepEstimate` and prints
    its fields."""
    import argparse

    from lab import sweep

    _, _, planned, book = priced
    for p in planned[::2]:
        _stored_kind(book, p.kind)
    monkeypatch.setattr(sweep, "request", lambda base, method, path, payload, token:
                        api.request(method, path, json=payload).json())
    file = tmp_path / "sweep.json"
    file.write_text(json.dumps(GOOD))
    args = argparse.Namespace(file=str(file), url="http://testserver", token=None, quiet=True,
                              dry_run=True, yes=True, wait=False)
    assert sweep.cmd_submit(args) == 0
    est = _estimate(api)
    printed = capsys.readouterr().out
    assert printed.strip() == sweep.describe_estimate(est)
    assert f"{est.runs} runs ({est.runnable} can start), {est.total_steps:,} gradient steps" in printed
    assert f"on {est.slots} parallel slot" in printed and "estimated wall time: " in printed


def test_the_first_kinds_timed_are_each_groups_cheapest_and_its_cheapest_pre_training_one(priced):
    from condt.throughput import step_flops
    from service.estimate import Kind, measure_order

    _, _, planned, _ = priced
    con = planned[-1].config  # a ConDT run: pre-trains
    configs = {v: con.model_copy(update={"variant": v}) for v in ("dt", "dt_rot", "condt_wo_prod", "condt")}
    for v in ("dt_rot", "dt"):
        configs[v] = configs[v].with_overrides({"train.pretrain_steps": 0})
    for v in ("condt_wo_prod", "condt"):  # the pre-training kinds dearer than DT+Rot
        configs[v] = configs[v].with_overrides({"train.batch_size": 2 * con.train.batch_size})
    kinds = {Kind.of(c, 1, planned[-1].kind.spec): v for v, c in configs.items()}
    order = [kinds[k] for k in measure_order(list(kinds))]
    flops = {v: step_flops(c)["main"] for v, c in configs.items()}
    assert order[0] == min(flops, key=flops.get) == "dt_rot"  # the cheapest, no pre-training
    assert order[1] == min(("condt_wo_prod", "condt"), key=flops.get)  # the cheapest pre-training one
    assert sorted(order) == sorted(configs) and flops[order[2]] <= flops[order[3]]


@pytest.mark.slow(reason="times the paper protocol's 30 kinds of Table 1 on a fresh machine (1-5 min)")
def test_table1_gym_gets_a_first_price_within_60_s_on_a_new_machine(tmp_path_factory, monkeypatch):
    """A fresh $CONDT_HOME, no datasets: every run is priced as its full-size dataset, first
    provisionally, within 60 s; the measuring says how far it is."""
    import time

    from service_testing import settings_env

    # a server of its own, without the token that this module's `api` fixture (alive meanwhile)
    # puts in the environment
    monkeypatch.delenv("CONDT_API_TOKEN", raising=False)

    body = json.loads((Path(__file__).parents[2] / "sweeps" / "table1-gym.json").read_text())
    home = tmp_path_factory.mktemp("fresh-home")
    with settings_env(CONDT_HOME=str(home)), \
            live_client(home / "service.db", scheduler=False) as client:
        t0 = time.monotonic()
        est = _estimate(client, body)
        assert est.measuring and est.wall_seconds is None and est.kinds == 30
        est = wait_for(lambda: (lambda e: e if e.wall_seconds is not None else None)(
            _estimate(client, body)), 60, "a first price")
        took = time.monotonic() - t0
        print(f"\nfirst price of table1-gym.json after {took:.0f} s: {est.kinds_measured} kinds "
              f"measured, {est.kinds_provisional} provisional")
        assert est.runs == 135 and est.wall_seconds > 0
        assert est.kinds_measured + est.kinds_provisional == 30
        assert est.measuring and est.measure_seconds_left is not None
        from service.estimate import measurer

        measurer().stop()  # the rest of the kinds are not needed here


def test_a_group_slow_to_time_is_first_timed_on_a_quick_probe_of_its_cheapest_kind(priced):
    """Atari's paper step (a Nature CNN over 30-frame windows, B = 128) takes seconds: its group
    is first timed at a 16th of the batch, a source for provisional prices within seconds."""
    from condt.data.catalog import get_spec
    from condt.experiment import resolve_config
    from service.estimate import QUICK_PROBE_FLOPS, Kind, assumed_facts, measure_order, quick_probes

    _, _, planned, _ = priced
    gym = list({p.kind.key: p.kind for p in planned}.values())
    assert quick_probes(measure_order(gym)) == []  # tiny kinds are timed as they are
    spec = get_spec("breakout")
    atari = [Kind.of(resolve_config(RunConfig(variant=v, dataset="breakout"), assumed_facts(spec)), 1, spec)
             for v in ("dt", "condt")]
    ordered = measure_order(atari)
    (quick,) = quick_probes(ordered)
    first = ordered[0]
    assert first.flops["main"] > QUICK_PROBE_FLOPS
    assert quick.config.train.batch_size == first.config.train.batch_size // 16
    assert quick.config.variant == first.config.variant and quick.group == first.group
    assert not quick.config.eval.export_embeddings and quick.config.eval.max_steps == 20
    assert quick.flops["main"] < first.flops["main"] / 10
    assert quick.key not in {k.key for k in atari}  # not a kind of the sweep
