"""What a user of MLflow sees of a sweep, asked of MLflow's own server: a sweep trained through the
real service (Ray, the SQLite stores) is read back through `mlflow server`'s REST API (runs/search,
the runs' dataset inputs, parent and children, system metrics, logged models, artifacts) and its
UI in headless chromium (the Dataset column names the dataset)."""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import pytest
from mlflow_testing import Server
from service_testing import TINY, lean, live_client, wait_for

pytestmark = pytest.mark.slow(reason="trains a sweep on Ray, starts an mlflow server and drives chromium")
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]


@pytest.fixture(scope="module")
def sweep(local_ray, stored_hopper, tmp_path_factory):
    """A finished sweep of 2 trials: (its id, the controller's instance id)."""
    with live_client(tmp_path_factory.mktemp("ui") / "service.db") as client:
        r = client.post("/api/sweeps", json={"name": "mlflow ui", "variants": ["dt", "condt"],
                                             "datasets": ["hopper-medium"], "seeds": [0],
                                             "config": lean(TINY)})
        assert r.status_code == 201, r.text
        sweep_id = r.json()["id"]
        done = wait_for(lambda: (s := client.get(f"/api/sweeps/{sweep_id}").json())["status"] in
                        ("succeeded", "failed", "cancelled") and s, 1200, "the sweep to finish")
        assert done["status"] == "succeeded", done
        instance = client.app.state.db.instance_id
        # the scheduler ends the parent on its next tick after the last run
        wait_for(lambda: _parent_status(sweep_id, instance) == "FINISHED", 60, "the parent to end")
        yield sweep_id, instance


def _parent_status(sweep_id: int, instance: str) -> str | None:
    from service_testing import mlflow_client

    c = mlflow_client()
    exp = c.get_experiment_by_name("condt").experiment_id
    runs = c.search_runs([exp], f"tags.`condt.sweep_key` = '{instance}/{sweep_id}'")
    return runs[0].info.status if runs else None


@pytest.fixture(scope="module")
def server(sweep, condt_home):
    """`mlflow server` over the store the service wrote."""
    s = Server(Path(condt_home) / "mlflow.db", Path(condt_home) / "mlartifacts", start_timeout_s=300)
    s.start()
    yield s
    s.stop()


def _api(server, method: str, path: str, **kw) -> dict:
    r = httpx.request(method, f"{server.uri}/api/2.0/mlflow/{path}", timeout=60, **kw)
    assert r.status_code == 200, r.text
    return r.json()


def _search(server, exp: str, flt: str) -> list[dict]:
    return _api(server, "POST", "runs/search", json={"experiment_ids": [exp], "filter": flt,
                                                      "max_results": 100}).get("runs", [])


def _what_mlflow_holds(server, exp: str) -> list[dict]:
    """Every run of the experiment, by id, status and the tags that link it (for a failure's
    message)."""
    keys = ("mlflow.parentRunId", "condt.role", "condt.sweep_key", "condt.run_key", "variant")
    return [{"id": r["info"]["run_id"], "status": r["info"]["status"],
             **{k: v for k, v in _tags(r).items() if k in keys}} for r in _search(server, exp, "")]


def _tags(run: dict) -> dict[str, str]:
    return {t["key"]: t["value"] for t in run["data"].get("tags", [])}


def test_the_rest_api_shows_one_parent_with_its_children_their_dataset_metrics_and_models(sweep, server):
    sweep_id, instance = sweep
    exp = _api(server, "GET", "experiments/get-by-name", params={"experiment_name": "condt"})["experiment"]
    assert {t["key"]: t["value"] for t in exp["tags"]}["mlflow.experimentKind"] == "custom_model_development"
    exp_id = exp["experiment_id"]
    [parent] = _search(server, exp_id, f"tags.`condt.sweep_key` = '{instance}/{sweep_id}'")
    parent_id = parent["info"]["run_id"]
    assert parent["info"]["status"] == "FINISHED" and _tags(parent)["condt.role"] == "sweep"
    children = _search(server, exp_id, f"tags.`mlflow.parentRunId` = '{parent_id}'")
    assert sorted(_tags(c)["variant"] for c in children) == ["condt", "dt"], \
        _what_mlflow_holds(server, exp_id)
    for child in children:
        assert child["info"]["status"] == "FINISHED"
        assert _tags(child)["condt.sweep_id"] == str(sweep_id)
        [inp] = child["inputs"]["dataset_inputs"]
        assert inp["dataset"]["name"] == "hopper-medium" and len(inp["dataset"]["digest"]) == 10
        assert {t["key"]: t["value"] for t in inp["tags"]}["mlflow.data.context"] == "training"
        metrics = {m["key"] for m in child["data"]["metrics"]}
        assert "system/cpu_utilization_percentage" in metrics and "eval/return_mean" in metrics
        [model] = child["outputs"]["model_outputs"]
        logged = _api(server, "GET", f"logged-models/{model['model_id']}")["model"]
        assert logged["info"]["name"] == "policy"
        assert logged["info"]["source_run_id"] == child["info"]["run_id"]
    digests = {c["inputs"]["dataset_inputs"][0]["dataset"]["digest"] for c in children}
    assert len(digests) == 1  # the same data, the same digest
    files = {f["path"] for folder in ("sweep", "results")
             for f in _api(server, "GET", "artifacts/list", params={"run_id": parent_id,
                                                                    "path": folder}).get("files", [])}
    assert files == {"sweep/payload.json", "sweep/estimate.json", "results/sweep.json", "results/runs.csv"}


def test_the_mlflow_ui_shows_the_dataset_in_the_runs_table(sweep, server, tmp_path):
    if not os.path.exists(CHROMIUM):
        pytest.skip("Debian chromium is not installed (apt-get install -y chromium)")
    from playwright.sync_api import sync_playwright

    sweep_id, instance = sweep
    exp = _api(server, "GET", "experiments/get-by-name", params={"experiment_name": "condt"})
    exp_id = exp["experiment"]["experiment_id"]
    [parent] = _search(server, exp_id, f"tags.`condt.sweep_key` = '{instance}/{sweep_id}'")
    [child, _] = _search(server, exp_id, f"tags.`mlflow.parentRunId` = '{parent['info']['run_id']}'")
    digest = child["inputs"]["dataset_inputs"][0]["dataset"]["digest"]
    shots = Path(os.environ.get("CONDT_SCREENSHOT_DIR") or tmp_path)
    # In its own thread: a browser session of another test module (tests/e2e's, session-scoped)
    # may still hold this thread's event loop, and Playwright's sync API refuses to run inside one.
    def look() -> list[str]:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            try:
                page = browser.new_page(viewport={"width": 1600, "height": 1000})
                page.goto(f"{server.uri}/#/experiments/{exp_id}/runs", timeout=120_000)
                row = page.locator('[role="row"]', has_text=f"sweep {sweep_id}: mlflow ui")
                row.wait_for(timeout=120_000)
                row.locator('button[data-component-id*="runnamecellrenderer"]').click()  # unfold its trials
                page.wait_for_selector("text=dt-hopper-medium-s0", timeout=60_000)
                page.screenshot(path=str(shots / "mlflow-runs.png"), full_page=True)
                print(f"screenshot: {shots / 'mlflow-runs.png'}")
                cells = page.locator('[role="gridcell"][col-id*="Dataset"]').all_inner_texts()
            finally:
                browser.close()
        return cells

    with ThreadPoolExecutor(1) as pool:
        cells = pool.submit(look).result()
    shown = [c for c in cells if c.startswith(f"hopper-medium ({digest})")]
    assert len(shown) >= 2 and all("Training" in c for c in shown), cells
