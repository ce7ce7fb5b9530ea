"""The dashboard's results bundle control, on the real app (scheduler off) with a token: the results
and sweeps pages carry an upload form whose script posts the file itself to ``POST /api/bundles``
through the same `apiFetch` (bearer token from the page's token box) as the sweep form; what it
posts is imported, listed with a remove button, and removed the way that button asks."""

from __future__ import annotations

import re

import pytest
from service_testing import live_client

TOKEN = "dashboard-bundle-token"


def _bundle() -> bytes:
    """A real bundle file (`service.bundles.format.write`) of one finished sweep of one run."""
    from condt.config import RunConfig
    from condt.data.registry import DatasetFacts
    from condt.presets import resolve_config
    from service.bundles import format

    cfg = resolve_config(RunConfig(dataset="hopper-medium", variant="dt", seed=0,
                                   train={"steps": 40}, eval={"episodes": 2, "every": 20}),
                         DatasetFacts("hopper-medium", 4000, 200, "generated:test")).model_dump(mode="json")
    when = "2026-01-02T03:04:05+00:00"
    run = {"source_id": 7, "variant": "dt", "dataset": "hopper-medium", "seed": 0, "status": "succeeded",
           "config": cfg, "resolved_config": cfg, "step": 40, "total_steps": 40,
           "latest_metrics": {"eval/return_mean": 812.5}, "error": None, "error_detail": None,
           "attempts": 1, "failures": 0, "resumed_from_step": None, "config_index": None, "params": None,
           "stop_reason": None, "stop_step": None, "worker": None, "dataset_source": "generated:test",
           "eval_history": [700.0, 812.5], "normalized_history": None, "total_seconds": 12.0,
           "embeddings": None, "created_at": when, "started_at": when, "finished_at": when,
           "commit": "feedfacecafe", "machine": {"host": "far-away", "cpu": "Other CPU", "device": "cpu"},
           "budget": "paper/40/0/2", "mlflow": None}
    sweep = {"source_id": 3, "name": "from afar", "created_at": when, "cancelled_at": None,
             "fidelity": "paper", "variants": ["dt"], "datasets": ["hopper-medium"], "seeds": [0],
             "config": {}, "search": None, "resources": None, "status": "succeeded", "payload": {},
             "runs": [run]}
    payload = {"name": "far results", "exported_at": when, "sweeps": [sweep],
               "source": {"instance": "elsewhere01", "host": "far-away", "exporter_commit": "abc",
                          "condt_version": "0.1.0"}}
    return format.write(payload, {"name": payload["name"]})


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    home = tmp_path_factory.mktemp("bundle_upload")
    with live_client(home / "service.db", scheduler=False, CONDT_API_TOKEN=TOKEN) as c:
        yield c


def test_the_results_and_sweeps_pages_post_a_bundle_file_with_the_pages_token(client):
    for page in ("/results/gym", "/results/overhead", "/"):
        html = client.get(page).text
        assert 'id="bundle-form"' in html and 'data-api="/api/bundles"' in html, page
        assert 'type="file" id="bundle-file"' in html and 'id="api-token"' in html, page
    script = client.get("/static/dashboard/dashboard.js").text
    handler = script[script.index('closest("#bundle-form")'):]
    handler = handler[:handler.index("});\n\n")]
    # the file itself is the body, sent by apiFetch: the bearer token of the page's token box
    assert re.search(r'apiFetch\(form\.dataset\.api, \{ method: "POST", headers: \{ "Content-Type": '
                     r'"application/zip" \}, body: input\.files\[0\] \}\)', handler), handler
    assert "askForToken" in handler and 'headers.Authorization = "Bearer " + t' in script


def test_what_the_form_posts_is_imported_listed_and_removed_by_its_button(client):
    data = _bundle()
    assert client.post("/api/bundles", content=data, headers={"Content-Type": "application/zip"}
                       ).status_code == 401  # the page then opens its token box
    auth = {"Authorization": f"Bearer {TOKEN}"}
    created = client.post("/api/bundles", content=data, headers=auth | {"Content-Type": "application/zip"})
    assert created.status_code == 201, created.text
    bundle = created.json()
    listing = client.get("/").text
    assert "far results" in listing and "imported · far results" in listing
    button = re.search(r'<button[^>]*id="remove-bundle-%d"[^>]*>' % bundle["id"], listing).group(0)
    assert f'data-action="/api/bundles/{bundle["id"]}"' in button and 'data-method="DELETE"' in button
    (sweep,) = bundle["sweeps"]
    page = client.get(f"/sweeps/{sweep['id']}").text
    assert 'id="imported-from"' in page and "far-away: Other CPU, cpu" in page and "feedfaceca" in page
    assert "1 of 1 imported: far results" in client.get("/results/gym?budget=paper/40/2").text
    assert client.request("DELETE", f"/api/bundles/{bundle['id']}", headers=auth).status_code == 200
    assert "far results" not in client.get("/").text
