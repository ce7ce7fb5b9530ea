"""POST /api/sweeps?dry_run=true: the sweep priced with this machine's measured step rates, and
nothing stored. The rates are measured by a real child process running the trainer."""

from __future__ import annotations

import json

import pytest
from service_testing import TINY, live_client, wait_for

GOOD = {"variants": ["dt", "condt"], "datasets": ["hopper-medium"], "seeds": [0, 1], "config": TINY}


@pytest.fixture(scope="module")
def api(tmp_path_factory, stored_hopper):
    with live_client(tmp_path_factory.mktemp("estimate") / "service.db", scheduler=False,
                     CONDT_API_TOKEN="sesame") as client:
        client.headers["Authorization"] = "Bearer sesame"
        yield client


def _estimate(api, body=GOOD):
    response = api.post("/api/sweeps?dry_run=true", json=body)
    assert response.status_code == 200, response.text
    return response.json()


def _measured(api, body=GOOD):
    return wait_for(lambda: (lambda e: None if e["measuring"] else e)(_estimate(api, body)), 180,
                    "the step rates to be measured", interval=1.0)


def test_a_dry_run_counts_the_grid_measures_once_and_stores_nothing(api, condt_home):
    first = _estimate(api)
    assert first["runs"] == first["runnable"] == 4
    # 60 main steps each, and 20 pre-training steps for the two ConDT runs
    assert first["total_steps"] == 4 * 60 + 2 * 20
    assert first["eval_episodes"] == 4 * 2 * 2  # 2 episodes at main steps 30 and 60
    assert first["measuring"] and (first["kinds"], first["kinds_measured"]) == (2, 0)
    est = _measured(api)
    assert (est["kinds"], est["kinds_measured"]) == (2, 2)
    assert est["wall_seconds"] > 0 and est["cpu_hours"] > 0 and est["slots"] >= 1
    assert [r["variant"] for r in est["per_run"]] == ["dt", "dt", "condt", "condt"]
    assert all(r["parts"]["main"] > 0 and r["parts"]["start"] > 0 for r in est["per_run"])
    assert all(r["parts"]["pretrain"] > 0 for r in est["per_run"] if r["variant"] == "condt")
    # four runs on the slots the cluster has: the wall time is at most the runs end to end
    assert est["wall_seconds"] <= sum(r["seconds"] for r in est["per_run"]) + 1e-6
    rates = json.loads((condt_home / "step_rates.json").read_text())
    (kinds,) = rates.values()
    assert len(kinds) == 2  # dt and condt; the seeds share them
    assert api.get("/api/sweeps").json() == []  # nothing was submitted
    # measured once: a second dry run answers from the stored rates
    again = _estimate(api)
    assert not again["measuring"] and again["wall_seconds"] == est["wall_seconds"]


def test_a_longer_budget_costs_more_and_a_missing_dataset_is_priced_with_a_warning(api):
    base = _measured(api)
    longer = _estimate(api, {**GOOD, "config": {**TINY, "train": {**TINY["train"], "steps": 600}}})
    assert longer["wall_seconds"] > base["wall_seconds"]
    est = _measured(api, {**GOOD, "datasets": ["hopper-medium", "walker2d-medium"]})
    assert est["runs"] == 8 and est["runnable"] == 4
    assert any("walker2d-medium is not on this machine" in p and "condt data info" in p
               for p in est["problems"])
    assert est["wall_seconds"] > base["wall_seconds"]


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
    problems: list[str] = []
    priced = [(p.config_index, p.params, p.dataset, p.variant, p.seed)
              for p in priced_plan(payload, problems)]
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
