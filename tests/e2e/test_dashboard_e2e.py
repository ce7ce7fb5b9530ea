"""The dashboard in a real browser against the real service: the form submits a sweep that then
trains for real (Ray, MLflow), the pages update live, and the paper's tables and Figs. 3 and 4
render from those runs. Every page is screenshotted."""

from __future__ import annotations

import json
import re
import time

import httpx
import pytest
from service_testing import TINY, lean  # the service tests' tiny trial: about a second of training

from condt.config import flatten
from dashboard.form import BUDGET_FIELDS

pytestmark = pytest.mark.slow(reason="drives chromium against a condt serve controller process")
# TINY as the form takes it: the budget fields, and the rest as "More overrides" lines
TINY_BUDGET = {k: v for k, v in flatten(TINY).items() if k in {key for key, _, _ in BUDGET_FIELDS}}
TINY_OVERRIDES = {k: v for k, v in flatten(TINY).items() if k not in TINY_BUDGET}
# the watched sweep trains for several seconds, so the 1.5 s polls catch its bars mid-way
WATCHED_BUDGET = {**TINY_BUDGET, "train.steps": 600, "eval.every": 300}
SWEEP_TIMEOUT_S = 150


def _fill_overrides(page, overrides: dict) -> None:
    page.fill("#overrides", "\n".join(f"{k}={v}" for k, v in overrides.items()))


def _api_422(base: str, payload: dict) -> dict[str, list[str]]:
    r = httpx.post(f"{base}/api/sweeps", json=payload, timeout=30)
    assert r.status_code == 422, r.text
    out: dict[str, list[str]] = {}
    for e in r.json()["detail"]:
        out.setdefault(e["loc"][1] if len(e["loc"]) > 1 else "", []).append(e["msg"])
    return out


def test_an_invalid_form_shows_the_apis_own_messages_inline(page, live_service, screenshot_dir):
    stored = httpx.get(f"{live_service}/api/sweeps", timeout=10).json()
    page.goto(f"{live_service}/sweeps/new")
    page.select_option("#preset", "gym:hopper-medium")  # "Table 1 row: hopper-medium"
    page.click("#apply-preset")
    assert page.eval_on_selector_all('input[name="variants"]:checked', "bs => bs.map(b => b.value)") == \
        ["dt", "dt_rot", "dt_prod", "condt_wo_prod", "condt"]
    assert page.input_value("#seeds") == "0, 1, 2" and "= 15 runs" in page.inner_text("#grid-size")
    for box in page.query_selector_all('input[name="variants"]'):
        box.uncheck()
    page.fill("#seeds", "0, -1")
    _fill_overrides(page, {"train.stepz": 5})
    page.check('input[name="datasets"][value="hopper-medium"]')
    page.click("#submit-sweep")  # no variant ticked
    page.wait_for_selector("#error-variants:not([hidden])")
    expected = _api_422(live_service, {"variants": [], "datasets": ["hopper-medium"], "seeds": [0, -1],
                                       "fidelity": "paper", "config": {"train": {"stepz": 5}}})
    assert page.inner_text("#error-variants") == " ".join(expected["variants"])
    assert page.inner_text("#error-seeds") == " ".join(expected["seeds"])
    assert page.inner_text("#error-config") == " ".join(expected["config"])
    assert "unknown config key 'train.stepz'" in page.inner_text("#error-config")
    assert page.is_visible("#form-errors") and page.evaluate("document.activeElement.id") == "form-errors"
    assert page.get_attribute('input[name="variants"][value="dt"]', "aria-invalid") == "true"
    page.screenshot(path=str(screenshot_dir / "sweeps-new-invalid.png"), full_page=True)
    assert httpx.get(f"{live_service}/api/sweeps", timeout=10).json() == stored  # nothing was submitted
    assert not page.errors


@pytest.fixture(scope="module")
def finished_sweep(browser, live_service, screenshot_dir):
    """Submit DT and ConDT x hopper-medium x seed 0 through the form with the keyboard-reachable
    controls, watch the sweep page update without reloading, and wait for both runs to finish."""
    context = browser.new_context(viewport={"width": 1280, "height": 800})
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(f"{live_service}/sweeps/new")
    page.fill("#name", "e2e: DT vs ConDT")
    for v in ("dt", "condt"):
        page.check(f'input[name="variants"][value="{v}"]')
    page.check('input[name="datasets"][value="hopper-medium"]')
    page.fill("#seeds", "0")
    for key, value in WATCHED_BUDGET.items():
        page.fill(f'[data-config-key="{key}"]', str(value))
    _fill_overrides(page, TINY_OVERRIDES)
    assert "= 2 runs" in page.inner_text("#grid-size")
    page.screenshot(path=str(screenshot_dir / "sweeps-new-filled.png"), full_page=True)
    page.focus("#submit-sweep")
    page.keyboard.press("Enter")
    page.wait_for_url(re.compile(r".*/sweeps/\d+$"), timeout=30_000)
    sweep_id = int(page.url.rsplit("/", 1)[1])
    page.evaluate("window.__noReload = true")
    seen_status, seen_progress, seen_run_progress = set(), set(), set()
    deadline = time.monotonic() + SWEEP_TIMEOUT_S
    shot = False
    while time.monotonic() < deadline:
        statuses = page.eval_on_selector_all("#runs-table tbody tr",
                                             "rows => rows.map(r => r.dataset.status)")
        seen_status.update(statuses)
        seen_progress.add(page.eval_on_selector(".sweep-summary progress", "p => p.value"))
        seen_run_progress.update(page.eval_on_selector_all(
            "#runs-table tbody tr .progress-cell progress", "ps => ps.map(p => p.value)"))
        if "running" in statuses and not shot:
            page.screenshot(path=str(screenshot_dir / "sweep-running.png"), full_page=True)
            shot = True
        if statuses and all(s in ("succeeded", "failed", "cancelled") for s in statuses):
            break
        time.sleep(0.25)
    assert page.evaluate("window.__noReload === true"), "the page reloaded"
    body = httpx.get(f"{live_service}/api/sweeps/{sweep_id}").json()
    assert [r["status"] for r in body["runs"]] == ["succeeded", "succeeded"], json.dumps(body)[:3000]
    page.wait_for_function("document.querySelectorAll('#runs-table tr[data-status=succeeded]').length == 2")
    page.screenshot(path=str(screenshot_dir / "sweep-finished.png"), full_page=True)
    context.close()
    assert not errors
    return {"id": sweep_id, "runs": body["runs"], "seen_status": seen_status,
            "seen_progress": seen_progress, "seen_run_progress": seen_run_progress}


def test_a_sweep_file_fills_the_form_and_estimate_cost_answers_from_the_api(page, live_service):
    before = len(httpx.get(f"{live_service}/api/sweeps", timeout=10).json())
    page.goto(f"{live_service}/sweeps/new")
    page.select_option("#preset", "file:table1-hopper-short")
    page.click("#apply-preset")
    assert "= 45 runs" in page.inner_text("#grid-size")
    assert page.input_value("#cfg-train-steps") == "800" and page.input_value("#cfg-eval-every") == "400"
    assert page.input_value("#overrides") == "train.warmup_steps=80"
    page.click("#estimate-sweep")
    page.wait_for_function("document.getElementById('estimate').innerText.includes('gradient steps')")
    text = page.inner_text("#estimate")
    # only hopper-medium is on the test service's machine: the other two are priced, and said so
    assert "45 runs (15 can start), 50,400 gradient steps, 900 evaluation episodes" in text
    assert "hopper-medium-replay is not on this machine" in text
    assert "Estimated wall time" in text or "Measuring this machine's step rates" in text
    assert len(httpx.get(f"{live_service}/api/sweeps", timeout=10).json()) == before  # nothing submitted
    assert not page.errors


def test_a_sweep_submitted_through_the_form_appears_and_progresses(page, live_service, finished_sweep):
    assert {"running", "succeeded"} <= finished_sweep["seen_status"]
    # the page followed the sweep live: a bar caught mid-way, then the sweep bar at 1, no reload
    live = finished_sweep["seen_progress"] | finished_sweep["seen_run_progress"]
    assert any(0 < p < 1 for p in live), live
    assert max(finished_sweep["seen_progress"]) == 1
    page.goto(live_service + "/")
    row = page.locator(f'tr[data-sweep-id="{finished_sweep["id"]}"]')
    assert "e2e: DT vs ConDT" in row.inner_text() and "succeeded" in row.inner_text()
    assert not page.errors


def test_table_1_renders_our_rows_beside_the_papers_numbers(page, live_service, finished_sweep):
    page.goto(f"{live_service}/results/gym")
    row = page.locator('#results-table tr[data-dataset="hopper-medium"]')
    dt, condt = row.locator('td[data-variant="dt"]'), row.locator('td[data-variant="condt"]')
    api = httpx.get(f"{live_service}/api/results/gym").json()
    ours = {r["variant"]: r for r in api["rows"] if r["dataset"] == "hopper-medium"}
    assert ours["dt"]["n"] == 1 and ours["condt"]["n"] == 1
    assert "n = 1" in dt.inner_text() and "paper 2097 ± 38.9" in dt.inner_text()
    assert "paper 2403 ± 30.6" in condt.inner_text()
    from dashboard.tables import fmt

    assert fmt(ours["condt"]["mean"]) in condt.inner_text()
    assert page.locator('#results-table tr[data-dataset="walker2d-medium"] td[data-variant="dt"]') \
        .inner_text().endswith("paper 3466 ± 56.3")
    verdict = page.locator('#verdicts-table tr[data-dataset="hopper-medium"]').inner_text()
    assert "ConDT > DT on hopper-medium" in verdict and "inconclusive" in verdict  # one seed each: no test
    assert "not comparable" in page.inner_text("aside.notice")
    page.click("text=normalised score (D4RL ×100)")
    assert ("score=normalized" in page.url
            and "paper 65.1" in row.locator('td[data-variant="dt"]').inner_text())
    assert not page.errors


def _plot_points(page, selector: str) -> int:
    """Marker points drawn in the plot's SVG."""
    page.wait_for_selector(f"{selector} svg.main-svg", timeout=20_000)
    return page.eval_on_selector_all(f"{selector} .scatterlayer .point", "ps => ps.length")


def _plotted_xs(page, selector: str) -> int:
    """Data points of every drawn line trace (long curves are drawn as lines without markers)."""
    page.wait_for_selector(f"{selector} svg.main-svg .scatterlayer .trace path.js-line", timeout=20_000)
    return page.eval_on_selector(selector, "gd => gd.data.reduce((n, t) => n + t.x.length, 0)")


def test_fig3_and_fig4_draw_svg_plots_from_the_real_runs(page, live_service, finished_sweep):
    page.goto(f"{live_service}/figures/similarity")
    curves = httpx.get(f"{live_service}/api/figures/similarity").json()
    assert {c["variant"] for c in curves} == {"dt", "condt"}
    traces = page.eval_on_selector_all("#fig3a .scatterlayer .trace", "ts => ts.length")
    assert traces == 2 and _plotted_xs(page, "#fig3a") == sum(len(c["positive"]) for c in curves)
    assert _plotted_xs(page, "#fig3b") == sum(len(c["negative"]) for c in curves)
    assert all(len(c["positive"]) >= 60 for c in curves)  # one point per log_every (10) steps
    assert "ConDT · L_SimRCRL" in page.inner_text("#fig3a")
    page.goto(f"{live_service}/figures/tsne")
    exports = {e["variant"]: e for e in httpx.get(f"{live_service}/api/figures/tsne").json()}
    assert set(exports) == {"dt", "condt"}
    for v in ("dt", "condt"):
        assert _plot_points(page, f"#fig4-{v}") == len(exports[v]["x"]) > 20
    titles = page.eval_on_selector_all(".plot .gtitle", "ts => ts.map(t => t.textContent)")
    assert titles[0].startswith("DT on hopper-medium") and titles[1].startswith("ConDT on hopper-medium")
    assert not page.errors


def test_run_page_draws_learning_curves_and_links_its_mlflow_run(page, live_service, finished_sweep):
    run = next(r for r in finished_sweep["runs"] if r["variant"] == "condt")
    page.goto(f"{live_service}/runs/{run['id']}")
    assert _plot_points(page, "#fig-eval") >= 2
    page.wait_for_selector("#fig-loss svg.main-svg")
    # L_DT, contrastive
    assert page.eval_on_selector_all("#fig-loss .scatterlayer .trace", "ts => ts.length") == 2
    assert _plot_points(page, "#fig-tsne") > 20
    assert run["mlflow_run_id"] in page.inner_text("#mlflow")
    assert "train.steps" in page.inner_text("main") and "test:rollouts-seed0" in page.inner_text("main")
    assert not page.errors


# every header value's content box (a Range over the dd's children: what overflows its column too)
HEADER_BOXES = """() => [...document.querySelectorAll('dl.facts > div > dd')].map(dd => {
  const range = document.createRange(); range.selectNodeContents(dd);
  const r = range.getBoundingClientRect();
  return {name: dd.previousElementSibling.textContent.trim(),
          x: r.left, y: r.top, right: r.right, bottom: r.bottom};
})"""


def test_the_run_pages_header_values_never_overlap_from_1000_to_1600_px(browser, live_service,
                                                                        finished_sweep):
    """No two values of the run page's header intersect, with the run's own text and with the
    longest progress text a paper-length run shows."""
    run = finished_sweep["runs"][0]
    for width in (1000, 1200, 1400, 1600):
        context = browser.new_context(viewport={"width": width, "height": 900})
        page = context.new_page()
        page.goto(f"{live_service}/runs/{run['id']}")
        page.wait_for_load_state("networkidle")
        for step in (None, "step 1000000 / 1000000"):
            if step is not None:
                page.evaluate("t => { document.getElementById('run-step').textContent = t; }", step)
            boxes = page.evaluate(HEADER_BOXES)
            assert len(boxes) >= 8, boxes
            overlaps = [(a["name"], b["name"]) for i, a in enumerate(boxes) for b in boxes[i + 1:]
                        if a["x"] < b["right"] - 0.5 and b["x"] < a["right"] - 0.5
                        and a["y"] < b["bottom"] - 0.5 and b["y"] < a["bottom"] - 0.5]
            assert not overlaps, (width, step, overlaps)
        context.close()


PAGES = ["/", "/sweeps/new", "/sweeps/{sweep}", "/runs/{run}", "/results/gym", "/results/atari",
         "/results/adroit", "/results/overhead", "/figures/similarity", "/figures/tsne"]


def test_every_page_renders_at_desktop_and_phone_widths(browser, live_service, finished_sweep,
                                                         screenshot_dir):
    ids = {"sweep": finished_sweep["id"], "run": finished_sweep["runs"][1]["id"]}
    for width, height in ((1280, 800), (390, 844)):
        context = browser.new_context(viewport={"width": width, "height": height})
        page = context.new_page()
        errors: list[str] = []
        page.on("pageerror", lambda e, errors=errors: errors.append(str(e)))
        page.on("console", lambda m, errors=errors: errors.append(m.text) if m.type == "error" else None)
        for path in PAGES:
            url = path.format(**ids)
            page.goto(live_service + url)
            page.wait_for_load_state("networkidle")
            if page.locator("[data-figure]").count():
                page.wait_for_selector("[data-figure] svg.main-svg")
            name = (url.strip("/").replace("/", "-") or "sweeps") + f"-{width}.png"
            page.screenshot(path=str(screenshot_dir / name), full_page=True)
            overflow = page.evaluate("document.documentElement.scrollWidth - window.innerWidth")
            assert overflow <= 1, f"{url} is {overflow}px wider than a {width}px screen"
        context.close()
        assert not errors, errors


def test_cancel_and_retry_buttons_act_through_the_api_and_the_page_follows(page, live_service,
                                                                            finished_sweep):
    """Runs last: a long run is cancelled from its sweep page, then retried from the same page."""
    payload = {"name": "e2e: cancel me", "variants": ["dt"], "datasets": ["hopper-medium"], "seeds": [7],
               "config": {"train": {"steps": 50_000, "log_every": 10},
                          "eval": {"episodes": 1, "max_steps": 50},
                          "model": {"embed_dim": 32, "n_layer": 1}}}
    page.goto(live_service + "/")
    page.evaluate("window.__noReload = true")
    created = httpx.post(f"{live_service}/api/sweeps", json=payload, timeout=30).json()
    run_id = created["runs"][0]["id"]
    page.wait_for_selector(f'tr[data-sweep-id="{created["id"]}"]', timeout=15_000)  # appears by itself
    assert page.evaluate("window.__noReload === true")
    page.click(f'tr[data-sweep-id="{created["id"]}"] a')
    row = f'#runs-table tr[data-run-id="{run_id}"]'
    page.wait_for_selector(f'{row}[data-status="running"]', timeout=60_000)
    page.once("dialog", lambda d: d.accept())
    page.click("#cancel-sweep")
    page.wait_for_selector(f'{row}[data-status="cancelled"]', timeout=60_000)
    assert not page.is_visible("#cancel-sweep")  # nothing left to cancel
    page.click(f"#retry-{run_id}")
    page.wait_for_selector(f'{row}:is([data-status="queued"], [data-status="running"])', timeout=30_000)
    assert httpx.get(f"{live_service}/api/runs/{run_id}").json()["status"] in ("queued", "running")
    httpx.post(f"{live_service}/api/sweeps/{created['id']}/cancel", timeout=30)  # leave nothing running
    page.wait_for_selector(f'{row}[data-status="cancelled"]', timeout=60_000)
    assert not page.errors


SEARCH = {"space": {"train.lr": {"loguniform": [1e-4, 3e-3]}}, "algorithm": "random", "num_samples": 4,
          "metric": "eval/normalized_mean", "mode": "max", "early_stop": "asha", "seed": 2}


def test_a_search_sweep_shows_its_ranked_configurations_and_plot_and_submits_the_best(page, live_service):
    """The acceptance search: random, 4 samples, ASHA, 2 seeds, tiny budget, on `condt serve`."""
    r = httpx.post(f"{live_service}/api/sweeps", timeout=60, json={
        "name": "e2e search", "variants": ["dt"], "datasets": ["hopper-medium"], "seeds": [0, 1],
        "config": lean(TINY), "search": SEARCH})
    assert r.status_code == 201, r.text
    sweep_id = r.json()["id"]
    assert len(r.json()["runs"]) == 8
    page.goto(f"{live_service}/sweeps/{sweep_id}")
    assert "random, 4 samples, ASHA early stopping" in page.inner_text("dl.facts")
    deadline = time.monotonic() + 4 * SWEEP_TIMEOUT_S  # 8 runs, two at a time
    url = f"{live_service}/api/sweeps/{sweep_id}"
    while httpx.get(url, timeout=30).json()["status"] in ("queued", "running"):
        assert time.monotonic() < deadline, "the search did not finish"
        time.sleep(0.3)
    sweep = httpx.get(f"{live_service}/api/sweeps/{sweep_id}", timeout=30).json()
    assert sweep["status"] == "succeeded", [(x["status"], x["error"]) for x in sweep["runs"]]
    results = httpx.get(f"{live_service}/api/sweeps/{sweep_id}/search", timeout=30).json()
    configs = results["configurations"]
    # ranked: the configurations none of whose seeds ASHA stopped, best first; then the stopped
    complete = [c for c in configs if not any(cell["stopped"] for cell in c["cells"])]
    unranked = [None] * (len(configs) - len(complete))
    assert [c["rank"] for c in configs] == [*range(1, len(complete) + 1), *unranked]
    assert sweep["counts"]["stopped"] == sum(cell["stopped"] for c in configs for cell in c["cells"])

    # the live section re-renders itself when the search changes; a reload shows the final state
    page.reload()
    rows = page.locator("#search-table tbody tr")
    assert rows.count() == 4
    from dashboard.tables import fmt

    for i, c in enumerate(configs):
        text = rows.nth(i).inner_text()
        assert text.startswith(str(c["rank"]) if c["rank"] else "–") and f"#{c['index']}" in text
        if c["mean"] is not None:
            assert fmt(c["mean"]) in text
    page.wait_for_selector("#search-plot svg.main-svg .scatterlayer .trace", timeout=20_000)
    lines = page.eval_on_selector("#search-plot", "gd => gd.data.filter(t => t.x[0] !== null).length")
    assert lines == sum(1 for c in configs if c["value"] is not None)
    assert all(c["value"] == c["mean"] for c in configs if c["mean"] is not None)
    plot = page.inner_text("#search-plot")
    assert "train.lr" in plot and "eval/normalized_mean" in plot

    if not complete:  # ASHA stopped a seed of every configuration: nothing to submit as the best
        assert page.locator("#best-form").count() == 0 and results["best"] is None
        assert not page.errors
        return
    page.fill("#best-seeds", "3")
    with page.expect_navigation():
        page.click("#run-best")
    assert re.search(r"/sweeps/(\d+)$", page.url)
    best = httpx.get(page.url.replace("/sweeps/", "/api/sweeps/"), timeout=30).json()
    assert best["seeds"] == [0, 1, 2] and best["search"] is None
    assert best["config"]["train.lr"] == configs[0]["params"]["train.lr"]
    httpx.post(f"{page.url.replace('/sweeps/', '/api/sweeps/')}/cancel", timeout=30)
    assert not page.errors
