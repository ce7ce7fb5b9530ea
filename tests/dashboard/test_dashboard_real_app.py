"""The pages as `lab/app.py` serves them: the real app (scheduler off), its real SQLite
database and query functions, a sweep submitted through the real API."""

from __future__ import annotations

import re

import pytest
from fastapi.testclient import TestClient


@pytest.fixture(scope="module")
def client(tmp_path_factory, condt_home):
    from lab.app import create_app
    from service.core.config import get_settings

    db = tmp_path_factory.mktemp("dashboard_db") / "service.db"
    mp = pytest.MonkeyPatch()
    mp.setenv("CONDT_DATABASE_URL", f"sqlite:///{db}")
    mp.delenv("CONDT_API_TOKEN", raising=False)
    get_settings.cache_clear()
    try:
        with TestClient(create_app(scheduler=False)) as c:
            yield c
    finally:
        mp.undo()
        get_settings.cache_clear()


def test_empty_service_still_shows_every_table_of_the_paper(client):
    assert "No sweeps yet" in client.get("/").text
    html = client.get("/results/atari").text
    assert "paper 48.8 ± 6.69" in html and "paper 71.1 ± 2.46" in html  # Breakout, DT and ConDT
    assert "paper 1883 ± 192" in client.get("/results/adroit").text  # Pen, DT+Prod
    assert "No run has logged" in client.get("/figures/similarity").text
    assert "No run has exported" in client.get("/figures/tsne").text


def test_a_submitted_sweep_shows_on_every_page_of_its_own(client, stored_hopper):
    """Its runs are queued because their dataset is there (a missing one fails at submission)."""
    r = client.post("/api/sweeps", json={"name": "pages", "variants": ["dt", "condt"],
                                         "datasets": ["hopper-medium"], "seeds": [0, 1]})
    assert r.status_code == 201, r.text
    sweep = r.json()
    listing = client.get("/").text
    assert f'data-sweep-id="{sweep["id"]}"' in listing and "pages" in listing
    page = client.get(f"/sweeps/{sweep['id']}").text
    assert page.count('data-status="queued"') == 4 and 'id="cancel-sweep"' in page
    assert 'data-poll="/api/sweeps/%d"' % sweep["id"] in page
    assert client.get(f"/sweeps/{sweep['id']}/live").status_code == 200
    run_id = sweep["runs"][0]["id"]
    run_page = client.get(f"/runs/{run_id}").text
    assert "DT on hopper-medium, seed 0" in run_page and 'id="fig-eval"' in run_page
    assert set(client.get(f"/runs/{run_id}/figures").json()) >= {"fig-eval", "fig-loss", "fig-tsne"}


def test_form_lists_the_registry_datasets_the_service_reports(client):
    html = client.get("/sweeps/new").text
    names = re.findall(r'name="datasets" value="([a-z0-9-]+)"', html)
    assert names == [d["name"] for d in client.get("/api/datasets").json()]
