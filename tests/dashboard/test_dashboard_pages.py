"""Every page renders from contract-shaped data (a stand-in for `service.sweeps` and
`service.results`), with real table markup, the paper's numbers, and plotly served locally."""

from __future__ import annotations

import contextlib
import json
import re

import pytest
from dashboard_fakes import FakeQueries
from fastapi import FastAPI
from fastapi.testclient import TestClient

from condt.config import VARIANT_LABELS, VARIANTS
from dashboard import routes

PAGES = ["/", "/sweeps/new", "/sweeps/1", "/sweeps/2", "/runs/4", "/runs/8", "/results/gym",
         "/results/atari", "/results/adroit", "/results/overhead", "/figures/similarity", "/figures/tsne"]


@pytest.fixture(scope="module")
def client():
    fake = FakeQueries()
    app = FastAPI()
    app.include_router(routes.router)
    app.dependency_overrides[routes.get_session] = lambda: None
    mp = pytest.MonkeyPatch()
    mp.setattr(routes, "sweeps", fake)
    mp.setattr(routes, "results", fake)
    with TestClient(app) as c:
        yield c
    mp.undo()


@pytest.mark.parametrize("url", PAGES)
def test_page_renders_and_loads_plotly_only_from_this_server(client, url):
    r = client.get(url)
    assert r.status_code == 200, r.text[:500]
    html = r.text
    assert "cdn.plot.ly" not in html and "https://" not in html.split("<footer")[0]
    for src in re.findall(r'<script src="([^"]+)"', html):
        assert src.startswith("/static/"), src
    if 'data-figure' in html:
        assert '<script src="/static/plotly.min.js">' in html


def test_plotly_js_is_the_packaged_copy(client):
    from pathlib import Path

    import plotly

    r = client.get("/static/plotly.min.js")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/javascript")
    assert r.content == (Path(plotly.__file__).parent / "package_data" / "plotly.min.js").read_bytes()


def test_static_route_serves_only_its_own_files(client):
    assert client.get("/static/dashboard/dashboard.js").status_code == 200
    for bad in ("routes.py", "..%2Froutes.py", "%2e%2e%2f%2e%2e%2fpyproject.toml"):
        assert client.get(f"/static/dashboard/{bad}").status_code == 404


def test_form_has_one_checkbox_per_variant_named_as_in_the_paper(client):
    html = client.get("/sweeps/new").text
    boxes = re.findall(r'<input type="checkbox" name="variants" value="([a-z_]+)"> ([^<]+)</label>', html)
    assert [v for v, _ in boxes] == list(VARIANTS)
    assert [label.strip() for _, label in boxes] == [VARIANT_LABELS[v] for v in VARIANTS]
    # datasets grouped by domain, availability shown
    for legend in ("OpenAI Gym / MuJoCo (Table 1)", "Atari (Table 2)", "Adroit hand (Table 3)"):
        assert f"<legend>{legend}</legend>" in html
    assert html.count('name="datasets"') == 16
    assert "not on this machine" in html and "available" in html
    assert 'data-config-key="train.steps"' in html and 'data-config-key="eval.episodes"' in html
    assert "Table 1 row: hopper-medium" in html


def test_table_1_shows_ours_beside_the_papers_numbers_and_a_verdict(client):
    html = client.get("/results/gym").text
    assert "<table" in html and '<th scope="col">ConDT w/o Prod</th>' in html
    assert "paper 2097 ± 38.9" in html and "paper 2403 ± 30.6" in html  # DT and ConDT, hopper-medium
    assert "1300 ± 28.9" in html  # our ConDT cell
    assert 'class="cell best"' in html
    assert "ConDT &gt; DT on hopper-medium" in html and "reproduced" in html
    assert "not comparable" in html and "generated" in html
    normalised = client.get("/results/gym?score=normalized&view=best").text
    assert "normalised score" in normalised and "paper 65.1" in normalised  # 2097 normalised (D4RL)


def test_view_and_score_are_validated(client):
    assert client.get("/results/gym?view=median").status_code == 422
    assert client.get("/results/nope").status_code == 422
    atari = client.get("/results/atari?score=normalized").text
    assert "normalised score (D4RL" not in atari.split("<aside")[0].split("Seed score")[0]


def test_table_7_shows_minutes_and_the_overhead_beside_the_papers(client):
    html = client.get("/results/overhead").text
    assert "ConDT % over DT" in html
    assert "paper 13.1 %" in html  # hopper-medium's reported ConDT gain
    assert "paper X" in html  # Pong's ConDT cell is an X in the paper


def test_missing_sweep_and_run_are_404_pages(client):
    for url in ("/sweeps/999", "/runs/999"):
        r = client.get(url)
        assert r.status_code == 404 and "There is no" in r.text


def test_run_page_has_config_provenance_and_figures(client):
    html = client.get("/runs/4").text
    for fig in ("fig-eval", "fig-loss", "fig-sim-pos", "fig-sim-neg", "fig-tsne", "fig-probe"):
        assert f'id="{fig}"' in html
    assert "train.steps" in html and "generated:ars-seed0" in html
    # the fake ConDT run's readers fall (the GPT input's linear one and the k-NN one before
    # LayerNorm, beyond their intervals): flagged in words
    assert 'id="state-lost"' in html and "state information lost in training" in html
    assert 'id="state-lost"' not in client.get("/runs/1").text  # DT keeps it
    assert 'id="run-target"' in html
    figs = client.get("/runs/4/figures").json()
    assert set(figs) == {"fig-eval", "fig-loss", "fig-sim-pos", "fig-sim-neg", "fig-tsne", "fig-probe"}
    # the two readers the fake run has, each with its interval as error bars
    probe = figs["fig-probe"]["data"]
    assert [t["name"] for t in probe] == ["state: GPT input, linear", "state: before LayerNorm, k-NN"]
    assert all(t["error_y"]["array"] and t["error_y"]["arrayminus"] for t in probe)


@contextlib.contextmanager
def _client(fake: FakeQueries):
    """A TestClient of the dashboard's routes over `fake`."""
    app = FastAPI()
    app.include_router(routes.router)
    app.dependency_overrides[routes.get_session] = lambda: None
    with pytest.MonkeyPatch.context() as mp, TestClient(app) as c:
        mp.setattr(routes, "sweeps", fake)
        mp.setattr(routes, "results", fake)
        yield c


def test_a_table_with_runs_of_two_budgets_shows_them_apart_each_labelled():
    fake = FakeQueries()
    longer = {"fidelity": "paper", "steps": 3000, "pretrain_steps": 0, "eval_episodes": 10}
    for i, (variant, seed, score) in enumerate([("dt", 0, 2000.0), ("dt", 1, 2100.0), ("condt", 0, 2500.0)]):
        rid = 100 + i
        fake.runs[rid] = {**fake.runs[1], "id": rid, "variant": variant, "seed": seed, "budget": longer,
                          "eval_history": [score]}
    with _client(fake) as c:
        html = c.get("/results/gym").text
        # auto: DT's cell takes the longer budget (2 seeds), ConDT's the short one (3 seeds vs 1)
        dt = re.search(r'data-variant="dt">(.*?)</td>', html, re.S).group(1)
        condt = re.search(r'data-variant="condt">(.*?)</td>', html, re.S).group(1)
        assert "3,000 steps, 10 eval episodes" in dt and "n = 2" in dt and "also 3 at 500 steps" in dt
        assert "500 steps, 5 eval episodes" in condt and "n = 3" in condt and "also 1 at 3,000 steps" in condt
        assert "of the paper&#39;s 100,000 steps" in dt or "of the paper's 100,000 steps" in dt
        assert "different budgets" in html  # the hopper-medium claim is not tested across budgets
        # the view control picks one budget for every cell
        assert 'href="?view=last&amp;score=return&amp;budget=paper/3000/10"' in html
        one = c.get("/results/gym?budget=paper/3000/10").text
        condt = re.search(r'data-variant="condt">(.*?)</td>', one, re.S).group(1)
        assert "n = 1" in condt and "3,000 steps" in condt
        assert c.get("/results/gym?budget=nonsense").status_code == 200  # falls back to auto


def test_results_pages_draw_learning_curves_of_the_cells_runs(client):
    html = client.get("/results/gym").text
    assert 'id="learning-curves"' in html and 'id="fig-curve-hopper-medium"' in html
    assert "hopper-medium: evaluation return" in html
    assert "No finished runs for this table yet" in client.get("/results/atari").text


def test_the_estimate_the_form_shows_is_read_by_the_estimate_models_field_names():
    """dashboard.js reads the dry run's answer by the names of `service.estimate.SweepEstimate`'s
    fields (a name the model lacks would print "undefined"), the ones the form shows among them."""
    from pathlib import Path

    import dashboard
    from service.estimate import SweepEstimate

    js = (Path(dashboard.__file__).parent / "static" / "dashboard.js").read_text()
    describe = re.search(r"function describeEstimate\(e\) \{(.*?)\n  \}\n", js, re.S).group(1)
    answer = re.search(r"function estimate\(form, attempt\) \{(.*?)\n  \}\n", js, re.S).group(1)
    read = set(re.findall(r"\be\.([a-z_]+)", describe)) | set(re.findall(r"\bbody\.([a-z_]+)", answer))
    assert read <= set(SweepEstimate.model_fields), read - set(SweepEstimate.model_fields)
    assert {"runs", "runnable", "total_steps", "eval_episodes", "wall_seconds", "slots", "cpu_hours",
            "measuring", "kinds", "kinds_measured", "kinds_provisional", "measure_seconds_left",
            "queued_ahead", "problems", "provisional"} <= read


def test_the_form_offers_the_sweep_files_and_an_estimate_button(client):
    html = client.get("/sweeps/new").text
    assert "table1-hopper-short.json" in html and "Sweep files (sweeps/)" in html
    assert 'id="estimate-sweep"' in html and 'id="estimate"' in html
    presets = {p["id"]: p for p in json.loads(re.search(
        r'<script type="application/json" id="presets-data">(.*?)</script>', html, re.S).group(1))}
    short = presets["file:table1-hopper-short"]
    assert short["budget"] == {"train.steps": 800, "train.pretrain_steps": 800, "eval.every": 400,
                               "eval.episodes": 10}
    assert short["overrides"] == ["train.warmup_steps=80"] and len(short["datasets"]) == 3




def test_run_page_shows_the_runtime_facts_the_worker_reported():
    """`Trainer.runtime` (the run's MLflow runtime.* tags, relayed by the worker): the CPU kernels,
    which linear kernel the run's precision ran and on which CPU."""
    fake = FakeQueries()
    fake.runs[4] = {**fake.runs[4], "worker": {"runtime": {
        "cpu_kernels": True, "linear_kernel": "plain", "cpu": "AMD EPYC 7763 64-Core Processor",
        "cpu_isa": "avx2", "bf16_native": False}}}
    with _client(fake) as c:
        html = c.get("/runs/4").text
    runtime = re.search(r'<div id="run-runtime">(.*?)</div>', html, re.S).group(1)
    assert "CPU kernels on" in runtime and "linear plain" in runtime
    assert "AMD EPYC 7763 64-Core Processor, avx2, no native bf16" in runtime
    assert "input gradient" not in runtime  # a plain linear has no such fact
    fake.runs[4]["worker"]["runtime"].update(linear_kernel="onednn_fused", input_grad_kernel="onednn",
                                             weight_grad_kernel="aten_mm")
    with _client(fake) as c:
        runtime = re.search(r'<div id="run-runtime">(.*?)</div>', c.get("/runs/4").text, re.S).group(1)
    assert "linear oneDNN fused, its input gradient oneDNN, its weight gradient ATen mm" in runtime
    fake.runs[4]["worker"]["runtime"].update(linear_kernel="fp32_compute")  # bf16 on an AVX2-only CPU
    fake.runs[4]["worker"]["runtime"].pop("input_grad_kernel")
    fake.runs[4]["worker"]["runtime"].pop("weight_grad_kernel")
    with _client(fake) as c:
        runtime = re.search(r'<div id="run-runtime">(.*?)</div>', c.get("/runs/4").text, re.S).group(1)
    assert "linear bf16 on fp32 GEMMs" in runtime and "input gradient" not in runtime
    fake.runs[4]["worker"]["runtime"].update(cpu="AMD EPYC", cpu_generation="family 26 model 2")
    with _client(fake) as c:  # a virtual machine's model name, and the generation beside it
        runtime = re.search(r'<div id="run-runtime">(.*?)</div>', c.get("/runs/4").text, re.S).group(1)
    assert "AMD EPYC (family 26 model 2), avx2" in runtime


def test_run_page_says_which_device_the_run_trained_on_and_why():
    fake = FakeQueries()
    reason = "auto: the trial reserved 0.5 GPU; torch sees it (CUDA_VISIBLE_DEVICES '0')"
    fake.runs[4] = {**fake.runs[4], "worker": {"runtime": {
        "device": "cuda", "device_reason": reason, "gpus_reserved": 0.5, "cpu_kernels": False}}}
    with _client(fake) as c:
        html = c.get("/runs/4").text
    runtime = re.search(r'<div id="run-runtime">(.*?)</div>', html, re.S).group(1)
    assert '<span id="run-device">cuda</span>' in runtime
    assert "(auto: the trial reserved 0.5 GPU; torch sees it (CUDA_VISIBLE_DEVICES &#39;0&#39;))" in runtime
