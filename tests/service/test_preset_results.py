"""The paper's recipe beside the authors' code in the results: a database whose hopper-medium
ConDT cell holds runs of both presets (put straight into a real app's SQLite database) gives both
in the API, their difference with a Welch test, a preset control on the page, and the exports say
which preset each cell shows. The state-information summary of a cell comes from its runs'
probe histories (`condt.tables.state_information`)."""

from __future__ import annotations

import csv
import io

import numpy as np
import pytest
from scipy import stats
from service_testing import TINY, live_client

from condt import mlflow_names as names
from condt import tables
from condt.config import RunConfig, flatten
from condt.records import Budget, RunRecord

VALUES = {("condt", "paper"): [60.0, 110.0, 85.0], ("condt", "reference"): [1150.0, 1210.0, 1260.0],
          ("dt", "paper"): [1400.0, 1450.0, 1380.0]}


def _config(variant: str, seed: int, fidelity: str) -> dict:
    from condt.data.registry import DatasetFacts
    from condt.experiment import resolve_config

    cfg = RunConfig(dataset="hopper-medium", variant=variant, seed=seed, fidelity=fidelity)
    cfg = cfg.with_overrides(flatten(TINY))
    facts = DatasetFacts("hopper-medium", 4000, 200, "generated:test-rollouts")
    return resolve_config(cfg, facts).model_dump(mode="json")


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    from service.models import Run, Sweep, utcnow

    with live_client(tmp_path_factory.mktemp("presets") / "service.db", scheduler=False) as client:
        with client.app.state.db.sessions() as session:
            for fidelity in ("paper", "reference"):
                sweep = Sweep(name=fidelity, fidelity=fidelity, variants=["dt", "condt"],
                              datasets=["hopper-medium"], seeds=[0, 1, 2], config={})
                session.add(sweep)
                session.flush()
                for (variant, f), values in VALUES.items():
                    if f != fidelity:
                        continue
                    for seed, value in enumerate(values):
                        cfg = _config(variant, seed, fidelity)
                        session.add(Run(
                            sweep_id=sweep.id, variant=variant, dataset="hopper-medium", seed=seed,
                            status="succeeded", config=cfg, resolved_config=cfg, total_steps=80,
                            step=80, checkpoint_dir=f"/nonexistent/{fidelity}-{variant}-{seed}",
                            eval_history=[value / 2, value], dataset_source="generated:test-rollouts",
                            total_seconds=30.0, finished_at=utcnow()))
            session.commit()
        yield client


def test_the_api_returns_both_presets_of_a_cell_with_their_difference(api):
    data = api.get("/api/results/gym").json()
    (c,) = data["preset_comparisons"]
    assert (c["dataset"], c["variant"], c["steps"], c["pretrain_steps"]) == ("hopper-medium", "condt", 60, 20)
    paper, ref = VALUES[("condt", "paper")], VALUES[("condt", "reference")]
    assert c["paper"]["n"] == c["reference"]["n"] == 3
    assert c["paper"]["mean"] == pytest.approx(np.mean(paper))
    assert c["reference"]["mean"] == pytest.approx(np.mean(ref))
    assert c["diff"] == pytest.approx(np.mean(paper) - np.mean(ref))
    se = np.hypot(np.std(paper, ddof=1) / np.sqrt(3), np.std(ref, ddof=1) / np.sqrt(3))
    assert c["diff_se"] == pytest.approx(se)
    assert c["p_value"] == pytest.approx(stats.ttest_ind(paper, ref, equal_var=False).pvalue)
    assert c["verdict"] == "reference preset higher"
    # auto shows the paper's preset where both have the same budget; the control picks either
    cells = {r["variant"]: r for r in data["rows"] if r["dataset"] == "hopper-medium"}
    assert cells["condt"]["fidelity"] == "paper" and cells["condt"]["p_vs_dt"] is not None
    assert cells["condt"]["target_returns"] == [3600.0]  # the paper's hopper target, from the presets
    ref_rows = api.get("/api/results/gym?preset=reference").json()["rows"]
    ref_cell = next(r for r in ref_rows if (r["dataset"], r["variant"]) == ("hopper-medium", "condt"))
    assert ref_cell["fidelity"] == "reference" and ref_cell["mean"] == pytest.approx(np.mean(ref))
    dt_ref = next(r for r in ref_rows if (r["dataset"], r["variant"]) == ("hopper-medium", "dt"))
    assert dt_ref["n"] == 0  # no DT run of the reference preset
    assert api.get("/api/results/gym?preset=nonsense").status_code == 422


def test_the_page_shows_the_difference_and_the_exports_carry_the_preset(api):
    page = api.get("/results/gym?preset=difference").text
    assert 'id="preset-table"' in page and 'id="preset-control"' in page
    diff = np.mean(VALUES[("condt", "paper")]) - np.mean(VALUES[("condt", "reference")])
    assert f"{diff:.0f}" in page and "reference preset higher" in page
    assert 'id="results-table"' not in page  # the difference view shows the comparison only
    both = api.get("/results/gym?preset=both").text
    assert 'id="results-table"' in both and 'id="preset-table"' in both
    assert "g₁ = 3600" in both  # the target each cell's runs were evaluated with
    text = api.get("/api/results/gym?format=csv&preset=reference").text
    lines = [ln for ln in text.splitlines() if ln and not ln.startswith("#")]
    rows = list(csv.DictReader(io.StringIO("\n".join(lines))))
    cell = next(r for r in rows if (r["dataset"], r["variant"]) == ("hopper-medium", "condt"))
    assert cell["fidelity"] == "reference" and cell["target_return"] == "3600"
    assert "preset = reference" in text and "paper vs reference preset, hopper-medium ConDT" in text


def test_a_cell_says_when_most_seeds_lost_their_state_information():
    def record(seed, readers, pretrain=3000):
        """readers: {(token, reader): [(step, r2, lo, hi)]}"""
        history = {names.probe_state(tok, rd, stat): [(p[0], p[i]) for p in points]
                   for (tok, rd), points in readers.items() for stat, i in (("", 1), ("lo", 2), ("hi", 3))}
        return RunRecord("hopper-medium", "condt", seed, eval_history=[50.0], pretrain_steps=pretrain,
                         probe_history=history, budget=Budget("paper", 3000, pretrain, 10))

    def falls(a, b, c):
        return [(0, a, a - 0.03, a + 0.03), (3000, b, b - 0.03, b + 0.03), (6000, c, c - 0.03, c + 0.03)]

    linear_falls = falls(0.62, 0.2, 0.25)
    runs = [record(0, {("post", "linear"): linear_falls, ("pre", "knn"): falls(0.8, 0.3, 0.3)}),
            record(1, {("post", "linear"): falls(0.60, 0.25, 0.3), ("pre", "knn"): falls(0.8, 0.35, 0.3)}),
            record(2, {("post", "linear"): falls(0.61, 0.55, 0.6), ("pre", "knn"): falls(0.8, 0.8, 0.8)})]
    (row,) = [r for r in tables.aggregate_table(runs, "gym") if r["variant"] == "condt" and r["n"]]
    info = row["state_information"]
    assert info["n"] == 3 and info["lost"] == 2 and info["hidden"] == 0
    assert info["initial"] == pytest.approx(0.61) and info["after_pretrain"] == pytest.approx(1.0 / 3)
    assert info["message"].startswith("state information lost in pre-training (2 of 3 seeds")

    # the same linear fall with the non-linear pre-LayerNorm reader kept: hidden, not lost
    hidden = [record(s, {("post", "linear"): linear_falls, ("pre", "knn"): falls(0.8, 0.79, 0.8)})
              for s in range(3)]
    (row,) = [r for r in tables.aggregate_table(hidden, "gym") if r["variant"] == "condt" and r["n"]]
    info = row["state_information"]
    assert info["lost"] == 0 and info["hidden"] == 3
    assert info["message"].startswith("state hidden, not erased (3 of 3 seeds")


def test_an_ablation_sweep_stays_out_of_the_presets_cell_and_is_shown_under_its_own_budget(tmp_path):
    """A grid sweep that sets a field of the recipe (here the frozen-return ablation) is kept out
    of the preset's cell at every budget: its runs are another budget, labelled with what it changed."""
    from service.models import Run, Sweep, utcnow

    with live_client(tmp_path / "service.db", scheduler=False) as client:
        with client.app.state.db.sessions() as session:
            for name, config, values in (("plain", {"train": {"steps": 80}}, [60.0, 110.0, 85.0]),
                                         ("frozen", {"train": {"pretrain_freeze_return": True}},
                                          [900.0, 950.0, 1000.0])):
                sweep = Sweep(name=name, fidelity="paper", variants=["condt"], datasets=["hopper-medium"],
                              seeds=[0, 1, 2], config=config)
                session.add(sweep)
                session.flush()
                for seed, value in enumerate(values):
                    cfg = _config("condt", seed, "paper")
                    session.add(Run(
                        sweep_id=sweep.id, variant="condt", dataset="hopper-medium", seed=seed,
                        status="succeeded", config=cfg, resolved_config=cfg, total_steps=80, step=80,
                        checkpoint_dir=f"/nonexistent/{name}-{seed}", eval_history=[value / 2, value],
                        dataset_source="generated:test-rollouts", total_seconds=30.0, finished_at=utcnow()))
            session.commit()

        def cell(**query):
            body = client.get("/api/results/gym", params=query).json()
            return next(r for r in body["rows"]
                        if r["dataset"] == "hopper-medium" and r["variant"] == "condt")

        shown = cell()
        assert shown["mean"] == pytest.approx(85.0) and shown["budget"]["recipe_id"] is None
        [other] = shown["other_budgets"]
        assert other["n"] == 3 and other["budget"]["recipe"] == ["train.pretrain_freeze_return=true"]
        key = other["budget"]["main"]
        ablation = cell(budget=key)
        assert ablation["mean"] == pytest.approx(950.0)
        assert ablation["budget"]["label"].endswith("; recipe changed: train.pretrain_freeze_return=true")
        page = client.get("/results/gym", params={"budget": key})
        assert page.status_code == 200 and "recipe changed: train.pretrain_freeze_return=true" in page.text
        assert client.get("/api/results/gym", params={"budget": key + "x"}).status_code == 422
