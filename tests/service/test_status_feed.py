"""GET /api/sweeps/{id} for pollers: the ETag / 304 contract, gzip, and invalidation by writes
(the scheduler's, seen within the cache window; the API's own, at once)."""

from __future__ import annotations

import gzip
import json
import time

import pytest
from service_testing import TINY, live_client
from sqlalchemy import update

from service.api.cache import Rendered, StatusCache
from service.api.status_feed import accepts_gzip, matches
from service.models import Run

GOOD = {"variants": ["dt", "condt"], "datasets": ["hopper-medium"], "seeds": [0], "config": TINY}
TTL_S = 0.3


@pytest.fixture(scope="module")
def api(tmp_path_factory, stored_hopper):
    with live_client(tmp_path_factory.mktemp("feed") / "service.db", scheduler=False,
                     CONDT_STATUS_CACHE_S=str(TTL_S)) as client:
        yield client


def _scheduler_writes_step(api, sweep_id: int, step: int) -> None:
    """What the scheduler (another process in `condt serve`) does: a run's progress, written to
    the database without the API knowing."""
    with api.app.state.db.session() as s:
        s.execute(update(Run).where(Run.sweep_id == sweep_id).values(step=step))
        s.commit()


def test_an_unchanged_status_is_304_without_a_body_and_a_changed_one_has_a_new_etag(api):
    sweep_id = api.post("/api/sweeps", json=GOOD).json()["id"]
    first = api.get(f"/api/sweeps/{sweep_id}", headers={"Accept-Encoding": "identity"})
    assert first.status_code == 200 and first.headers["cache-control"] == "no-cache"
    assert "content-encoding" not in first.headers
    tag = first.headers["etag"]
    assert tag.startswith('"') and tag.endswith('"') and len(tag) > 10
    assert first.json()["id"] == sweep_id and [r["step"] for r in first.json()["runs"]] == [0, 0]

    again = api.get(f"/api/sweeps/{sweep_id}", headers={"If-None-Match": tag})
    assert again.status_code == 304 and again.content == b""
    assert "content-length" not in again.headers or again.headers["content-length"] == "0"
    assert again.headers["etag"].removesuffix('-gzip"').strip('"') == tag.strip('"')
    time.sleep(TTL_S * 2)  # rendered again after the window: the same JSON, the same tag
    assert api.get(f"/api/sweeps/{sweep_id}", headers={"If-None-Match": tag}).status_code == 304

    _scheduler_writes_step(api, sweep_id, 7)
    time.sleep(TTL_S * 2)
    changed = api.get(f"/api/sweeps/{sweep_id}", headers={"If-None-Match": tag,
                                                          "Accept-Encoding": "identity"})
    assert changed.status_code == 200 and changed.headers["etag"] != tag
    assert [r["step"] for r in changed.json()["runs"]] == [7, 7]
    assert api.get(f"/api/sweeps/{sweep_id}", headers={
        "If-None-Match": f'"unrelated", {changed.headers["etag"]}'}).status_code == 304


def test_gzip_is_served_to_clients_that_accept_it_with_its_own_tag(api):
    sweep_id = api.post("/api/sweeps", json=GOOD).json()["id"]
    plain = api.get(f"/api/sweeps/{sweep_id}", headers={"Accept-Encoding": "identity"})
    zipped = api.get(f"/api/sweeps/{sweep_id}", headers={"Accept-Encoding": "gzip, deflate"})
    assert zipped.status_code == 200 and zipped.headers["content-encoding"] == "gzip"
    assert zipped.headers["vary"] == "Accept-Encoding"
    assert zipped.content == plain.content  # httpx decodes it: the same JSON
    assert int(zipped.headers["content-length"]) < len(plain.content) / 2
    assert zipped.headers["etag"] == plain.headers["etag"][:-1] + '-gzip"'
    # either tag revalidates either encoding: one JSON
    for tag in (plain.headers["etag"], zipped.headers["etag"], "W/" + zipped.headers["etag"]):
        assert api.get(f"/api/sweeps/{sweep_id}", headers={"If-None-Match": tag}).status_code == 304


def test_a_mutation_through_the_api_invalidates_at_once(tmp_path, stored_hopper):
    # a window far longer than the test: only the invalidation can make the cancel visible
    with live_client(tmp_path / "service.db", scheduler=False, CONDT_STATUS_CACHE_S="60") as api:
        sweep_id = api.post("/api/sweeps", json=GOOD).json()["id"]
        before = api.get(f"/api/sweeps/{sweep_id}")
        assert before.json()["status"] == "queued"
        _scheduler_writes_step(api, sweep_id, 5)  # not seen: the cache window has 60 s to go
        assert api.get(f"/api/sweeps/{sweep_id}", headers={
            "If-None-Match": before.headers["etag"]}).status_code == 304

        assert api.post(f"/api/sweeps/{sweep_id}/cancel").status_code == 200
        after = api.get(f"/api/sweeps/{sweep_id}", headers={"If-None-Match": before.headers["etag"]})
        assert after.status_code == 200 and after.headers["etag"] != before.headers["etag"]
        assert after.json()["status"] == "cancelled"
        assert [r["status"] for r in after.json()["runs"]] == ["cancelled", "cancelled"]

        run_id = after.json()["runs"][0]["id"]
        assert api.post(f"/api/runs/{run_id}/retry").status_code == 200
        retried = api.get(f"/api/sweeps/{sweep_id}", headers={"If-None-Match": after.headers["etag"]})
        assert retried.status_code == 200 and retried.json()["runs"][0]["status"] == "queued"


def test_a_missing_sweep_is_404_and_not_cached(api):
    r = api.get("/api/sweeps/999999")
    assert r.status_code == 404 and "sweep 999999 does not exist" in r.json()["detail"]
    assert "etag" not in r.headers
    assert api.get("/api/sweeps/999999", headers={"If-None-Match": "*"}).status_code == 404


def test_a_render_that_began_before_a_clear_is_not_stored():
    cache = StatusCache(60)
    generation = cache.generation
    cache.clear()  # a mutation committed while the render read the old rows
    cache.put(1, Rendered(b'{"old": true}'), generation)
    assert cache.get(1) is None
    cache.put(1, Rendered(b'{"new": true}'), cache.generation)
    assert json.loads(cache.get(1).body) == {"new": True}
    assert gzip.decompress(cache.get(1).gzipped) == b'{"new": true}'
    assert StatusCache(0).get(1) is None  # a window of 0 turns the cache off


def test_header_parsing():
    r = Rendered(b"{}")
    assert matches(f'"{r.tag}"', r) and matches(f'W/"{r.tag}-gzip"', r) and matches("*", r)
    assert not matches(None, r) and not matches('"abc"', r) and not matches(f'"{r.tag}x"', r)
    assert accepts_gzip("gzip, deflate, br") and accepts_gzip("br;q=1.0, gzip;q=0.5")
    assert not accepts_gzip(None) and not accepts_gzip("identity") and not accepts_gzip("gzip;q=0")
    assert not accepts_gzip("deflate, br")


def test_a_cached_status_still_needs_the_token_where_reads_are_protected(tmp_path, stored_hopper):
    with live_client(tmp_path / "service.db", scheduler=False, CONDT_STATUS_CACHE_S="60",
                     CONDT_API_TOKEN="sesame", CONDT_PROTECT_READS="1") as api:
        bearer = {"Authorization": "Bearer sesame"}
        sweep_id = api.post("/api/sweeps", json=GOOD, headers=bearer).json()["id"]
        first = api.get(f"/api/sweeps/{sweep_id}", headers=bearer)
        assert first.status_code == 200  # now in the cache, where the fast path finds it
        for headers in ({}, {"Authorization": "Bearer wrong"}, {"If-None-Match": first.headers["etag"]}):
            r = api.get(f"/api/sweeps/{sweep_id}", headers=headers)
            assert r.status_code == 401 and "Bearer" in r.json()["detail"], headers
        again = api.get(f"/api/sweeps/{sweep_id}", headers=bearer | {"If-None-Match": first.headers["etag"]})
        assert again.status_code == 304
