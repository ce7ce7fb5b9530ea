"""Hyperparameter search: the payload's `search` block, Tune's objects driven by the service, and
search sweeps run on real Ray with tiny runs.

The first half needs no Ray cluster (validation, Tune's generator, Optuna and ASHA saved and
restored as the database keeps them); the second runs sweeps through the real app and scheduler.
"""

from __future__ import annotations

import pickle

import pytest
from service_testing import LONG, TINY, lean, live_client, sweep_mlflow_runs, wait_for

from service.api.schemas.requests import SweepCreate
from service.search.searchers import Suggester, expand, planned_configurations
from service.search.stopping import EarlyStopper
from service.sweeps import sweep_status

GRID = {"variants": ["dt"], "datasets": ["hopper-medium"], "seeds": [0, 1], "config": lean(TINY)}


def _payload(**search) -> dict:
    return {**GRID, "search": search}


# -- validation ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def api(tmp_path_factory, stored_hopper):
    with live_client(tmp_path_factory.mktemp("search_api") / "service.db", scheduler=False) as client:
        yield client


@pytest.mark.parametrize("search, words", [
    ({"space": {}}, ["at least one axis"]),
    ({"space": {"train.lr": {"logunifrom": [1e-5, 1e-3]}}},
     ["train.lr", "unknown kind 'logunifrom'", "loguniform"]),
    ({"space": {"train.lr": {"loguniform": [0, 1e-3]}}}, ["train.lr", "low > 0"]),
    ({"space": {"train.lr": {"uniform": [1e-3, 1e-5]}}}, ["train.lr", "low < high"]),
    ({"space": {"train.lr": {"loguniform": [1e-5]}}}, ["train.lr", "[low, high]"]),
    ({"space": {"train.nonsense": {"grid": [1, 2]}}}, ["train.nonsense"]),
    ({"space": {"train.batch_size": {"grid": [16, -4]}}}, ["train.batch_size", "-4"]),
    ({"space": {"seed": {"grid": [1, 2]}}}, ["seed", "top-level"]),
    ({"space": {"train.steps": {"grid": [10, 20]}}}, ["train.steps", "also set in config"]),
    ({"space": {"train.lr": {"grid": [1e-3, 1e-3]}}}, ["train.lr", "duplicates"]),
    ({"space": {"train.betas": {"grid": [[0.9, 0.95], [0.9, 0.95]]}}}, ["train.betas", "duplicates"]),
    ({"space": {"train": {"grid": [1, 2]}, "train.lr": {"grid": [1e-4, 1e-3]}}}, ["'train'", "'train.lr'"]),
    ({"space": {"train.betas": {"choice": [[0.9, 0.95], [0.9, 0.99]]}}, "algorithm": "optuna"},
     ["train.betas", "optuna chooses among"]),
    ({"space": {"train.lr": {"loguniform": [1e-5, 1e-3]}}, "algorithm": "grid"},
     ["grid axes only", "random"]),
    ({"space": {"train.lr": {"grid": [1e-5, 1e-3]}}, "algorithm": "optuna"}, ["optuna", "choice"]),
    ({"space": {"train.lr": {"grid": [1e-5, 1e-3]}}, "metric": "return"}, ["'return'", "eval/"]),
    ({"space": {"train.lr": {"grid": [1e-5, 1e-3]}}, "early_stop": "hyperband"}, ["early_stop", "asha"]),
    ({"space": {"train.lr": {"loguniform": [1e-5, 1e-3]}}, "num_samples": 1000},
     ["2000 runs", "1000 configurations"]),
    ({"algorithm": "list"}, ["'list' needs configurations"]),
    ({"algorithm": "list", "configurations": [{}], "space": {"train.lr": {"grid": [1e-4]}}},
     ["`configurations`, not `space`"]),
    ({"configurations": [{}]}, ["configurations are for algorithm 'list'"]),
    ({"algorithm": "list", "configurations": [{"train.lr": 1e-4}, {"train": {"lr": 1e-4}}]},
     ["configurations[1] repeats configurations[0]"]),
    ({"algorithm": "list", "configurations": [{}, {"train.steps": 10}]},
     ["configurations[1]['train.steps']", "also set in config"]),
    ({"algorithm": "list", "configurations": [{"seed": 3}]}, ["configurations[0]['seed']", "top-level"]),
    ({"algorithm": "list", "configurations": [{}, {"model.embedding": "conv"}]},
     ["configurations[1]", "model.embedding"]),
    ({"algorithm": "list", "configurations": [{}], "early_stop": "asha"}, ["early_stop"]),
])
def test_a_bad_search_block_is_a_422_that_names_the_key(api, search, words):
    r = api.post("/api/sweeps", json=_payload(**search))
    assert r.status_code == 422, r.text
    text = r.text
    for word in words:
        assert word in text, (word, text)
    assert api.get("/api/sweeps").json() == []  # nothing was stored


def test_a_search_block_is_in_the_openapi_schema(api):
    schema = api.get("/openapi.json").json()["components"]["schemas"]
    fields = set(schema["SearchSpec"]["properties"])
    assert {"space", "algorithm", "num_samples", "metric", "mode", "early_stop"} <= fields


# -- Tune's objects, without a cluster ------------------------------------------------------------
def _search(**fields):
    return SweepCreate.model_validate(_payload(**fields)).search.model_dump()


def test_grid_axes_multiply_and_random_axes_are_sampled_num_samples_times_by_tune():
    grid = _search(space={"train.lr": {"grid": [1e-3, 3e-4]}, "model.dropout": {"grid": [0.0, 0.1]}},
                   algorithm="grid")
    configs = expand(grid)
    assert planned_configurations(grid) == 4
    assert sorted((c["train.lr"], c["model.dropout"]) for c in configs) == [
        (3e-4, 0.0), (3e-4, 0.1), (1e-3, 0.0), (1e-3, 0.1)]

    mixed = _search(space={"train.lr": {"loguniform": [1e-5, 1e-2]}, "model.dropout": {"grid": [0.0, 0.1]}},
                    num_samples=3, seed=7)
    configs = expand(mixed)
    assert len(configs) == planned_configurations(mixed) == 6
    assert sorted(c["model.dropout"] for c in configs) == [0.0] * 3 + [0.1] * 3
    assert all(1e-5 <= c["train.lr"] <= 1e-2 for c in configs) and len({c["train.lr"] for c in configs}) == 6
    assert expand(mixed) == configs  # seeded: a dry run prices what will run
    assert expand({**mixed, "seed": 8}) != configs


def test_a_space_of_eval_fields_alone_expands_and_is_priced(api):
    """Tune reads a dict whose only key is "eval" as an expression: a space of nothing but
    eval.* axes, nested as Tune's examples nest them, was a 500 at the dry run."""
    grid = _search(space={"eval.target_return": {"grid": [1800.0, 3600.0]}}, algorithm="grid")
    assert expand(grid) == [{"eval.target_return": 1800.0}, {"eval.target_return": 3600.0}]
    optuna = _search(space={"eval.target_return": {"uniform": [1800.0, 3600.0]}}, algorithm="optuna",
                     num_samples=2)
    assert 1800.0 <= Suggester(optuna, None).suggest(0)["eval.target_return"] <= 3600.0
    payload = _payload(space={"eval.target_return": {"grid": [1800.0, 3600.0]}}, algorithm="grid")
    r = api.post("/api/sweeps?dry_run=true", json=payload)
    assert r.status_code == 200, r.text
    assert r.json()["runs"] == 2 * len(GRID["seeds"])


def test_a_list_search_runs_its_configurations_as_given_and_ranks_them_on_the_sweep_page(api):
    """An ablation: the sweep's config as it is, then one change at a time. Each configuration
    runs every grid point; the search's axes are the keys the configurations set."""
    listed = [{}, {"model.embedding": "mlp"}, {"train": {"embedding_lr_scale": 1.0}},
              {"train.embedding_lr_scale": 1.0, "model.embedding": "mlp"}]
    search = _search(algorithm="list", configurations=listed)
    assert planned_configurations(search) == 4
    assert expand(search) == [{}, {"model.embedding": "mlp"}, {"train.embedding_lr_scale": 1.0},
                              {"train.embedding_lr_scale": 1.0, "model.embedding": "mlp"}]
    r = api.post("/api/sweeps", json=_payload(algorithm="list", configurations=listed))
    assert r.status_code == 201, r.text
    sweep_id = r.json()["id"]
    runs = api.get(f"/api/sweeps/{sweep_id}").json()["runs"]
    assert len(runs) == 4 * len(GRID["seeds"])
    by_index = {run["config_index"]: run for run in runs}
    assert not by_index[0]["params"] and by_index[3]["params"] == expand(search)[3]
    resolved = api.get(f"/api/runs/{by_index[3]['id']}").json()["config"]
    assert resolved["model"]["embedding"] == "mlp" and resolved["train"]["embedding_lr_scale"] == 1.0
    assert api.get(f"/api/runs/{by_index[0]['id']}").json()["config"]["model"]["embedding"] == "linear"
    results = api.get(f"/api/sweeps/{sweep_id}/search").json()
    assert results["algorithm"] == "list" and results["planned_configurations"] == 4
    assert results["axes"] == ["model.embedding", "train.embedding_lr_scale"]
    page = api.get(f"/sweeps/{sweep_id}")
    assert page.status_code == 200 and "<code>train.embedding_lr_scale</code>" in page.text
    assert api.post(f"/api/sweeps/{sweep_id}/cancel").status_code == 200


def test_optuna_suggestions_survive_a_save_and_restore_and_learn_from_results():
    search = _search(space={"train.lr": {"loguniform": [1e-5, 1e-2]},
                            "model.dropout": {"choice": [0.0, 0.1]}}, algorithm="optuna", num_samples=6)
    first = Suggester(search, None)
    a, b = first.suggest(0), first.suggest(1)
    assert set(a) == {"train.lr", "model.dropout"} and 1e-5 <= a["train.lr"] <= 1e-2
    first.complete(0, 1.5)
    state = first.dump()

    again = Suggester(search, state)  # as after a controller restart
    assert again.completed == {0}
    again.complete(1, None)  # every run of configuration 1 failed
    c = again.suggest(2)
    study = again.searcher._ot_study
    assert [t.state.name for t in study.trials] == ["COMPLETE", "FAIL", "RUNNING"]
    assert study.trials[0].value == 1.5 and c != a and c != b


def test_asha_stops_a_run_that_trails_at_a_rung_and_its_state_survives_a_restart():
    search = _search(space={"train.lr": {"grid": [1e-3, 1e-9]}}, metric="loss/dt", mode="min",
                     early_stop="asha")
    stopper = EarlyStopper(search, None)
    kw = {"max_t": 200, "grace_period": 40}
    for step, loss in [(10, 0.9), (40, 0.30), (80, 0.20)]:  # a good run, alone at its rungs
        assert stopper.consider("1", "dt|hopper-medium", step, loss, **kw) is None
    state = stopper.dump()
    restored = EarlyStopper(search, state)
    assert restored.consider("2", "dt|hopper-medium", 20, 0.95, **kw) is None  # before the first rung
    reason = restored.consider("2", "dt|hopper-medium", 40, 0.95, **kw)
    assert reason is not None and "main step 40" in reason and "loss/dt = 0.95" in reason
    assert "above the cutoff 0.3" in reason and "rung of 40" in reason
    # another variant x dataset is judged on its own
    assert restored.consider("3", "condt|hopper-medium", 40, 0.95, **kw) is None
    assert set(pickle.loads(restored.dump())["groups"]) == {"dt|hopper-medium", "condt|hopper-medium"}


def test_the_stoppers_record_of_rung_values_is_the_one_asha_keeps():
    """The stop reason is told from the stopper's own record, never from ASHA's private
    bookkeeping; this compares the two, so a Ray version that records elsewhere is caught here."""
    search = _search(space={"train.lr": {"grid": [1e-3, 1e-9]}}, metric="loss/dt", mode="min",
                     early_stop="asha", asha={"reduction_factor": 3.0})
    stopper = EarlyStopper(search, None)
    kw = {"max_t": 400, "grace_period": 10}
    results = [(str(i % 4), step, 1.0 / (1 + i) + (i % 4) * 0.1) for i, step in
               enumerate([5, 10, 10, 12, 30, 31, 45, 90, 95, 100, 270, 280, 300, 350])]
    for trial, step, loss in results:
        stopper.consider(trial, "dt|hopper-medium", step, loss, **kw)
    bracket = stopper._live["dt|hopper-medium"]._trial_info["0"]
    asha = {float(milestone): dict(recorded) for milestone, recorded in bracket._rungs}
    ours = EarlyStopper(search, stopper.dump()).rungs["dt|hopper-medium"]
    assert {m: v for m, v in ours.items() if v} == {m: v for m, v in asha.items() if v}
    assert sorted(asha) == [10.0, 30.0, 90.0, 270.0]


def test_early_stopped_runs_are_not_failures_and_a_search_with_runs_to_make_is_not_done():
    assert sweep_status(["succeeded", "stopped"], cancelled=False) == "succeeded"
    assert sweep_status(["succeeded", "failed", "stopped"], cancelled=False) == "failed"
    assert sweep_status(["succeeded"], cancelled=False, pending=2) == "running"
    assert sweep_status([], cancelled=False, pending=2) == "queued"
    assert sweep_status(["succeeded"], cancelled=True, pending=2) == "succeeded"


# -- search sweeps on real Ray --------------------------------------------------------------------
@pytest.fixture(scope="module")
def live(local_ray, stored_hopper, tmp_path_factory):
    with live_client(tmp_path_factory.mktemp("search_live") / "service.db") as client:
        yield client


def _finished(client, sweep_id):
    sweep = client.get(f"/api/sweeps/{sweep_id}").json()
    return sweep if sweep["status"] in ("succeeded", "failed", "cancelled") else None


@pytest.fixture(scope="module")
def asha_sweep(live):
    """Three learning rates of which one cannot learn (1e-9), ranked by the DT loss; two start
    at once (two CPUs), the bad one only when a good one has finished, so the good ones have set
    the rungs it is judged at. Submitted first, so that it runs beside the grid test's sweep.
    1000 steps (a few seconds a run): the bad run is judged at step 80 or so and must still be
    training when the stop reaches it, a tick or two later (at 200 steps it had sometimes
    finished by then, and its MLflow run ended FINISHED)."""
    config = lean({**LONG, "train": {**LONG["train"], "steps": 1000, "log_every": 10}})
    r = live.post("/api/sweeps", json={
        "variants": ["dt"], "datasets": ["hopper-medium"], "seeds": [0], "config": config,
        "search": {"space": {"train.lr": {"grid": [3e-3, 1e-3, 1e-9]}}, "algorithm": "grid",
                   "metric": "loss/dt", "mode": "min", "early_stop": "asha",
                   "asha": {"grace_period": 40, "reduction_factor": 2}}})
    assert r.status_code == 201, r.text
    return r.json()["id"]


@pytest.mark.slow(reason="trains a search sweep of 3 or 4 runs on Ray (minutes)")
def test_a_grid_of_two_axes_with_2_seeds_runs_each_pair_and_ranks_its_configurations(live, asha_sweep):
    # two axes (their product is tested without Ray, in the fast tier), two configurations
    r = live.post("/api/sweeps", json=_payload(
        space={"train.lr": {"grid": [1e-3, 3e-4]}, "model.dropout": {"grid": [0.1]}}, algorithm="grid"))
    assert r.status_code == 201, r.text
    sweep_id = r.json()["id"]
    assert len(r.json()["runs"]) == 4
    sweep = wait_for(lambda: _finished(live, sweep_id), 600, "the grid search to finish")
    assert sweep["status"] == "succeeded", [(x["status"], x["error"]) for x in sweep["runs"]]
    assert sweep["n_runs"] == sweep["planned_runs"] == 4 and sweep["search"]["algorithm"] == "grid"
    pairs = {(x["config_index"], x["seed"]) for x in sweep["runs"]}
    assert pairs == {(i, s) for i in range(2) for s in (0, 1)}
    run = live.get(f"/api/runs/{sweep['runs'][0]['id']}").json()
    assert run["config"]["train"]["lr"] == run["params"]["train.lr"]  # the values reach the run

    results = live.get(f"/api/sweeps/{sweep_id}/search").json()
    configs = results["configurations"]
    assert [c["rank"] for c in configs] == [1, 2]
    means = [c["mean"] for c in configs]
    assert means == sorted(means, reverse=True)  # eval/normalized_mean, mode max: best first
    for c in configs:
        (cell,) = c["cells"]
        assert cell["n"] == 2 and cell["se"] is not None and len(cell["run_ids"]) == 2
    best = results["best"]
    assert best["seeds"] == [0, 1, 2, 3, 4] and best["config"]["train.lr"] == configs[0]["params"]["train.lr"]
    assert SweepCreate.model_validate(best).search is None  # a plain sweep of the best, fixed
    # the paper tables never mix a search's configurations into their cells
    table = live.get("/api/results/gym", params={"sweep_id": sweep_id}).json()
    assert not [row for row in table["rows"] if row.get("n")]


@pytest.mark.slow(reason="trains a search sweep of 3 or 4 runs on Ray (minutes)")
def test_asha_stops_the_run_that_cannot_learn_early_and_it_is_not_a_failure(live, asha_sweep):
    sweep = wait_for(lambda: _finished(live, asha_sweep), 600, "the ASHA search to finish")
    assert sweep["status"] == "succeeded", [(x["status"], x["error"]) for x in sweep["runs"]]
    bad = next(x for x in sweep["runs"] if x["params"]["train.lr"] == 1e-9)
    assert bad["status"] == "stopped", bad
    assert "ASHA" in bad["stop_reason"] and "loss/dt" in bad["stop_reason"]
    assert bad["step"] < bad["total_steps"] and sweep["counts"]["stopped"] >= 1
    assert 40 <= bad["stop_step"] < 1000 and f"at main step {bad['stop_step']}:" in bad["stop_reason"]
    assert sweep["counts"]["failed"] == 0
    assert any(x["status"] == "succeeded" for x in sweep["runs"])
    results = live.get(f"/api/sweeps/{asha_sweep}/search").json()
    last = results["configurations"][-1]
    assert last["params"]["train.lr"] == 1e-9 and last["rank"] is None
    assert last["cells"][0]["stopped"] == 1 and last["cells"][0]["stopped_at"] == [bad["stop_step"]]

    def mlflow_says_stopped():  # the trial ends its MLflow run as it stops, a moment after the row
        (m,) = [m for m in sweep_mlflow_runs(asha_sweep, instance_filter=live.app.state.db.instance_id)
                if m.info.run_id == bad["mlflow_run_id"]]
        return m.info.status == "KILLED" and "ASHA" in m.data.tags.get("condt.stopped_early", "") and m

    wait_for(mlflow_says_stopped, 120, "the stopped run's MLflow run to end KILLED with the reason")


@pytest.mark.slow(reason="trains a search sweep of 3 or 4 runs on Ray (minutes)")
def test_a_random_search_with_3_samples_runs_3_configurations(live):
    r = live.post("/api/sweeps", json={**GRID, "seeds": [0], "search": {
        "space": {"train.lr": {"loguniform": [1e-4, 3e-3]}}, "num_samples": 3, "seed": 1}})
    assert r.status_code == 201, r.text
    sweep = wait_for(lambda: _finished(live, r.json()["id"]), 400, "the random search to finish")
    assert sweep["status"] == "succeeded"
    lrs = {x["params"]["train.lr"] for x in sweep["runs"]}
    assert len(sweep["runs"]) == 3 and len(lrs) == 3 and all(1e-4 <= lr <= 3e-3 for lr in lrs)
