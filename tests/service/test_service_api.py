"""The REST API without Ray: validation (422s that name the field and the allowed values), the
bearer token, the paper tables before any run, state conflicts and path traversal."""

from __future__ import annotations

import os

import pytest
from service_testing import TINY, live_client

GOOD = {"variants": ["dt", "condt"], "datasets": ["hopper-medium"], "seeds": [0, 1], "config": TINY}


@pytest.fixture(scope="module", params=[
    "sqlite", pytest.param("postgres", marks=pytest.mark.slow(reason="starts a PostgreSQL server"))])
def api(request, tmp_path_factory, stored_hopper):
    """The same API over the default SQLite file and over a real PostgreSQL server."""
    db = (tmp_path_factory.mktemp("api") / "service.db" if request.param == "sqlite"
          else request.getfixturevalue("postgres_server")("condt_api"))
    with live_client(db, scheduler=False, CONDT_MAX_GRID_SIZE="20") as client:
        yield client


def _errors(response) -> list[dict]:
    assert response.status_code == 422, response.text
    return response.json()["detail"]


def _one_error(response) -> tuple[list, str]:
    errors = _errors(response)
    return errors[0]["loc"], errors[0]["msg"]


def test_a_valid_sweep_is_201_with_one_queued_run_per_grid_point(api):
    r = api.post("/api/sweeps", json={**GOOD, "name": "grid"})
    assert r.status_code == 201
    body = r.json()
    assert body["name"] == "grid"
    assert [(x["variant"], x["seed"], x["status"]) for x in body["runs"]] == [
        ("dt", 0, "queued"), ("dt", 1, "queued"), ("condt", 0, "queued"), ("condt", 1, "queued")]
    sweep = api.get(f"/api/sweeps/{body['id']}").json()
    assert sweep["status"] == "queued" and sweep["n_runs"] == 4 and sweep["counts"]["queued"] == 4
    run = api.get(f"/api/runs/{body['runs'][0]['id']}").json()
    assert run["config"]["train"]["steps"] == 60 and run["config"]["variant"] == "dt"
    assert run["total_steps"] == 60  # dt: no pre-training
    # resolved once, at submission: the presets' values are there before any worker ran
    assert run["config_resolved"] and run["config"]["train"]["lr"] == 1e-4
    assert run["config"]["model"]["max_ep_len"] == 1000 and run["dataset_source"] == "generated:test-rollouts"
    assert api.get(f"/api/runs/{body['runs'][2]['id']}").json()["total_steps"] == 80
    assert any(s["id"] == body["id"] for s in api.get("/api/sweeps").json())


def test_a_sweep_of_both_presets_runs_every_grid_point_under_each(api):
    r = api.post("/api/sweeps", json={**GOOD, "fidelity": ["paper", "reference"]})
    assert r.status_code == 201
    runs = [api.get(f"/api/runs/{x['id']}").json() for x in r.json()["runs"]]
    assert [(x["config"]["fidelity"], x["variant"], x["seed"]) for x in runs] == [
        (f, v, s) for f in ("paper", "reference") for v in ("dt", "condt") for s in (0, 1)]
    ref_condt = next(x for x in runs if x["config"]["fidelity"] == "reference" and x["variant"] == "condt")
    assert ref_condt["config"]["contrastive"]["loss"] == "ntxent"  # the code's, resolved at submission
    sweep = api.get(f"/api/sweeps/{r.json()['id']}").json()
    assert sweep["fidelity"] == "paper+reference" and sweep["n_runs"] == 8
    assert api.post("/api/sweeps?dry_run=true", json={**GOOD, "fidelity": ["paper", "reference"]}
                    ).json()["runs"] == 8
    for bad in ([], ["paper", "paper"], ["paper", "code"]):
        assert api.post("/api/sweeps", json={**GOOD, "fidelity": bad}).status_code == 422


def test_a_run_whose_dataset_is_missing_fails_at_submission_and_retry_says_why(api):
    body = api.post("/api/sweeps", json={**GOOD, "variants": ["dt"], "seeds": [0],
                                         "datasets": ["hopper-medium", "walker2d-medium-expert"]}).json()
    ok, missing = (api.get(f"/api/runs/{r['id']}").json() for r in body["runs"])
    assert ok["status"] == "queued" and missing["status"] == "failed"
    assert "condt data generate walker2d-medium-expert" in missing["error"]
    assert not missing["config_resolved"] and missing["total_steps"] is None
    r = api.post(f"/api/runs/{missing['id']}/retry")
    assert r.status_code == 409 and "condt data generate walker2d-medium-expert" in r.json()["detail"]


def test_unknown_variant_names_the_field_and_the_five_variants(api):
    loc, msg = _one_error(api.post("/api/sweeps", json={**GOOD, "variants": ["dt", "condtx"]}))
    assert loc == ["body", "variants", 1]
    assert all(v in msg for v in ("'dt'", "'dt_rot'", "'dt_prod'", "'condt_wo_prod'", "'condt'"))


def test_unknown_dataset_names_the_field_and_the_registry_names(api):
    loc, msg = _one_error(api.post("/api/sweeps", json={**GOOD, "datasets": ["hopper-mediun"]}))
    assert loc == ["body", "datasets", 0]
    assert "'hopper-medium'" in msg and "'pen'" in msg and "'breakout'" in msg


@pytest.mark.parametrize("field", ["variants", "datasets", "seeds"])
def test_empty_lists_are_rejected(api, field):
    loc, msg = _one_error(api.post("/api/sweeps", json={**GOOD, field: []}))
    assert loc == ["body", field] and "at least one" in msg
    if field == "variants":  # the message names the choices
        assert "dt, dt_rot, dt_prod, condt_wo_prod, condt" in msg


def test_negative_seeds_are_rejected(api):
    loc, msg = _one_error(api.post("/api/sweeps", json={**GOOD, "seeds": [0, -1]}))
    assert loc == ["body", "seeds", 1] and "greater than or equal to 0" in msg


def test_duplicates_are_rejected_and_named(api):
    loc, msg = _one_error(api.post("/api/sweeps", json={**GOOD, "seeds": [3, 1, 3]}))
    assert loc == ["body", "seeds"] and "repeated: 3" in msg


def test_unknown_config_keys_name_the_allowed_ones(api):
    loc, msg = _one_error(api.post("/api/sweeps", json={**GOOD, "config": {"train": {"lrx": 1}}}))
    assert loc == ["body", "config"]
    assert "unknown config key 'train.lrx'" in msg and "warmup_steps" in msg
    loc, msg = _one_error(api.post("/api/sweeps", json={**GOOD, "config": {"trian.lr": 1}}))
    assert "'trian' is not a section" in msg and "model, train, contrastive, eval" in msg


def test_bad_config_values_name_the_key(api):
    _, msg = _one_error(api.post("/api/sweeps", json={**GOOD, "config": {"train.steps": -5}}))
    assert "train.steps" in msg and "greater than or equal to 0" in msg
    _, msg = _one_error(api.post("/api/sweeps", json={**GOOD, "config": {"model": 3}}))
    assert "model" in msg


def test_config_cannot_override_the_grid(api):
    _, msg = _one_error(api.post("/api/sweeps", json={**GOOD, "config": {"seed": 4}}))
    assert "config may not set seed" in msg and "'seeds'" in msg


def test_an_oversized_grid_is_422_with_the_limit_and_its_setting(api):
    payload = {**GOOD, "variants": ["dt", "dt_rot", "dt_prod"], "seeds": list(range(7))}
    loc, msg = _one_error(api.post("/api/sweeps", json=payload))
    assert loc == ["body"]
    assert "21 runs" in msg and "at most 20" in msg and "CONDT_MAX_GRID_SIZE" in msg


def test_unknown_top_level_fields_are_rejected(api):
    loc, msg = _one_error(api.post("/api/sweeps", json={**GOOD, "steps": 5}))
    assert loc == ["body", "steps"] and "Extra inputs are not permitted" in msg


def test_missing_things_are_404_and_retrying_an_unfinished_run_is_409(api):
    assert api.get("/api/sweeps/999999").status_code == 404
    assert api.get("/api/runs/999999").status_code == 404
    assert api.post("/api/sweeps/999999/cancel").status_code == 404
    assert api.get("/api/sweeps/0").status_code == 422  # ids start at 1
    run_id = api.post("/api/sweeps", json=GOOD).json()["runs"][0]["id"]
    r = api.post(f"/api/runs/{run_id}/retry")
    assert r.status_code == 409 and "queued" in r.json()["detail"]


def test_cancel_marks_queued_runs_cancelled_and_retry_queues_them_again(api):
    sweep = api.post("/api/sweeps", json=GOOD).json()
    cancelled = api.post(f"/api/sweeps/{sweep['id']}/cancel").json()
    assert cancelled["status"] == "cancelled"
    assert {r["status"] for r in cancelled["runs"]} == {"cancelled"}
    run_id = sweep["runs"][0]["id"]
    assert api.post(f"/api/runs/{run_id}/retry").json()["status"] == "queued"
    assert api.get(f"/api/sweeps/{sweep['id']}").json()["status"] == "running"  # in progress again


@pytest.mark.parametrize("table", ["gym", "atari", "adroit", "overhead"])
def test_every_paper_cell_is_a_row_before_any_run(api, table):
    from condt import paper

    cells = [(d, v) for d in paper.table_datasets(table) for v in paper.table_variants(table)
             if paper.paper_cell(table, d, v) is not None]
    body = api.get(f"/api/results/{table}").json()
    rows = [r for r in body["rows"] if r["in_paper"]]
    assert [(r["dataset"], r["variant"]) for r in rows] == cells
    assert all(r["n"] == 0 and r["mean"] is None and r["paper_mean"] is not None for r in rows)
    assert body["title"].startswith("Table")


def test_results_reject_unknown_tables_and_views_naming_the_allowed_values(api):
    loc, msg = _one_error(api.get("/api/results/table9"))
    assert loc == ["path", "table"] and "'gym', 'atari', 'adroit' or 'overhead'" in msg
    loc, msg = _one_error(api.get("/api/results/gym?view=median"))
    assert loc == ["query", "view"] and "'last', 'best' or 'avg_last_3'" in msg
    assert api.get("/api/results/gym?view=best&score=normalized").json()["view"] == "best"


def test_the_gym_table_carries_the_papers_numbers(api):
    rows = {(r["dataset"], r["variant"]): r for r in api.get("/api/results/gym").json()["rows"]}
    assert rows[("hopper-medium", "condt")]["paper_mean"] == 2403
    assert rows[("hopper-medium", "dt")]["paper_se"] == 38.9


@pytest.mark.parametrize("path", [
    "../../../../etc/passwd", "..%2F..%2F..%2Fetc%2Fpasswd", "%2e%2e/%2e%2e/%2e%2e/etc/passwd",
    "/etc/passwd", "%2Fetc%2Fpasswd", "....//....//etc/passwd", "checkpoint.pt%00.txt",
])
def test_file_endpoints_never_escape_the_run_directory(api, path):
    run_id = api.post("/api/sweeps", json=GOOD).json()["runs"][0]["id"]
    r = api.get(f"/api/runs/{run_id}/files/{path}")
    assert r.status_code == 404
    assert "root:" not in r.text


def test_a_symlink_out_of_the_run_directory_is_not_followed(api, tmp_path):
    run_id = api.post("/api/sweeps", json=GOOD).json()["runs"][0]["id"]
    run_dir = api.get(f"/api/runs/{run_id}").json()
    from sqlalchemy import select

    from service.models import Run

    with api.app.state.db.session() as s:
        ckpt = s.scalars(select(Run.checkpoint_dir).where(Run.id == run_id)).one()
    os.makedirs(ckpt, exist_ok=True)
    secret = tmp_path / "secret.txt"
    secret.write_text("secret")
    os.symlink(secret, os.path.join(ckpt, "link.txt"))
    (open(os.path.join(ckpt, "notes.txt"), "w")).write("ok")
    assert api.get(f"/api/runs/{run_id}/files/link.txt").status_code == 404
    assert api.get(f"/api/runs/{run_id}/files/notes.txt").text == "ok"
    assert "notes.txt" in api.get(f"/api/runs/{run_id}").json()["checkpoint_files"]
    assert run_dir["status"] == "queued"


def test_health_answers_without_a_scheduler(api):
    body = api.get("/api/health").json()
    assert body["status"] == "ok" and body["database"] == "ok"
    assert body["scheduler"]["state"] == "disabled"


def test_datasets_lists_all_sixteen_grouped_by_domain(api):
    rows = api.get("/api/datasets").json()
    assert len(rows) == 16
    domains = [r["domain"] for r in rows]
    assert domains == sorted(domains, key=["gym", "atari", "adroit"].index)


def test_mutations_need_the_bearer_token_when_one_is_set(tmp_path):
    with live_client(tmp_path / "auth.db", scheduler=False, CONDT_API_TOKEN="s3cret") as c:
        r = c.post("/api/sweeps", json=GOOD)
        assert r.status_code == 401 and "Authorization: Bearer" in r.json()["detail"]
        assert r.headers["www-authenticate"] == "Bearer"
        wrong = c.post("/api/sweeps", json=GOOD, headers={"Authorization": "Bearer nope"})
        assert wrong.status_code == 401
        ok = c.post("/api/sweeps", json=GOOD, headers={"Authorization": "Bearer s3cret"})
        assert ok.status_code == 201
        sweep_id = ok.json()["id"]
        assert c.post(f"/api/sweeps/{sweep_id}/cancel").status_code == 401
        assert c.post(f"/api/runs/{ok.json()['runs'][0]['id']}/retry").status_code == 401
        assert c.get(f"/api/sweeps/{sweep_id}").status_code == 200  # reading needs no token
        assert c.get("/api/results/gym").status_code == 200


def test_the_contract_functions_exist_with_their_names():
    """docs/service-contract.md: the dashboard calls these."""
    from service import results, sweeps

    for name in ("list_sweeps", "get_sweep", "get_run", "submit_sweep", "cancel_sweep", "retry_run"):
        assert callable(getattr(sweeps, name)), name
    for name in ("metric_history", "run_metrics", "run_embedding_export", "results_table",
                 "similarity_curves", "tsne_exports", "imported_bundles", "dataset_choices"):
        assert callable(getattr(results, name)), name


def test_the_demo_sweep_is_a_valid_payload():
    from lab.demo import DATASET, demo_config
    from service.api.schemas.requests import SweepCreate

    sweep = SweepCreate(variants=["dt", "dt_rot", "dt_prod", "condt_wo_prod", "condt"],
                        datasets=[DATASET], seeds=[0, 1], config=demo_config(300))
    assert len(sweep.variants) * len(sweep.datasets) * len(sweep.seeds) == 10


def test_the_cli_has_serve_and_demo_commands():
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "lab", "serve", "--help"], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0 and "--port" in out.stdout and "127.0.0.1" in out.stdout
    out = subprocess.run([sys.executable, "-m", "lab", "demo", "--help"], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0 and "--seeds" in out.stdout
