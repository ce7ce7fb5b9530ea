"""condt/tables/: mu +- SE tables, Welch tests, budgets, verdicts, average gains."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from condt import paper
from condt import tables as A
from condt.data.catalog import normalized_score
from condt.records import Budget, MainBudget, RunRecord


def run(dataset, variant, seed, history, **extra):
    return RunRecord(dataset, variant, seed, history, **extra)


# -- aggregation --------------------------------------------------------------------------------
def test_mean_se_equals_hand_computation():
    mean, se, n = A.mean_se([1.0, 2.0, 3.0, 4.0])
    # sample variance = (2.25 + 0.25 + 0.25 + 2.25) / 3 = 5/3; SE = sqrt(5/3) / 2
    assert (mean, n) == (2.5, 4) and se == pytest.approx(math.sqrt(5 / 3) / 2)
    assert A.mean_se([7.0]) == (7.0, None, 1)
    assert A.mean_se([]) == (None, None, 0)
    assert A.mean_se([1.0, None, float("nan"), 3.0]) == (2.0, pytest.approx(1.0), 2)


def test_welch_t_test_equals_hand_computation():
    a, b = [1.0, 2.0, 3.0, 4.0], [2.0, 4.0, 6.0, 8.0, 10.0]
    va, vb = np.var(a, ddof=1) / 4, np.var(b, ddof=1) / 5
    t = (np.mean(a) - np.mean(b)) / math.sqrt(va + vb)
    df = (va + vb) ** 2 / (va ** 2 / 3 + vb ** 2 / 4)  # Welch-Satterthwaite
    assert A.welch_t_test(a, b) == pytest.approx(2 * stats.t.sf(abs(t), df))
    assert A.welch_t_test(b, a, alternative="greater") == pytest.approx(stats.t.sf(abs(t), df))
    assert A.welch_t_test([1.0], b) is None and A.welch_t_test(a, []) is None
    assert A.welch_t_test([1.0, 1.0], [2.0, 2.0]) is None  # zero variance on both sides


def test_select_eval_views():
    h = [10.0, 30.0, 20.0, 16.0, 12.0]
    assert A.select_eval(h, "last") == 12.0
    assert A.select_eval(h, "best") == 30.0
    assert A.select_eval(h, "avg_last_3") == pytest.approx(16.0)
    assert A.select_eval([4.0, 8.0], "avg_last_3") == 6.0  # fewer than three evaluations
    assert A.select_eval([], "last") is None
    with pytest.raises(ValueError, match="last, best, avg_last_3"):
        A.select_eval(h, "median")


def test_aggregate_table_has_every_paper_cell_without_runs():
    for table in paper.RESULT_TABLES:
        rows = A.aggregate_table([], table)
        assert [(r["dataset"], r["variant"]) for r in rows] == [
            (d, v) for d in paper.table_datasets(table) for v in paper.table_variants(table)]
        for r in rows:
            cell = paper.paper_cell(table, r["dataset"], r["variant"])
            assert (r["mean"], r["se"], r["n"], r["p_vs_dt"]) == (None, None, 0, None)
            assert (r["paper_mean"], r["paper_se"]) == (cell.mean, cell.se) and r["in_paper"]


def test_aggregate_table_numbers_with_runs():
    runs = [run("hopper-medium", "dt", s, [100.0, v]) for s, v in enumerate([1000.0, 1100.0, 1200.0])]
    runs += [run("hopper-medium", "condt", s, [v, 50.0], dataset_source="generated:ars-seed0")
             for s, v in enumerate([1500.0, 1600.0, 1800.0])]
    runs += [run("hopper-medium", "condt", 2, [1700.0, 50.0]),  # same seed again: the later record wins
             run("pen", "dt_rot", 0, [5.0]),  # not in Table 3, and not in Table 1
             run("breakout", "dt", 0, [3.0])]
    rows = {(r["dataset"], r["variant"]): r for r in A.aggregate_table(runs, "gym", view="last")}
    dt = rows[("hopper-medium", "dt")]
    assert (dt["mean"], dt["n"], dt["seeds"]) == (1100.0, 3, [0, 1, 2])
    assert dt["se"] == pytest.approx(100.0 / math.sqrt(3))
    best = {(r["dataset"], r["variant"]): r for r in A.aggregate_table(runs, "gym", view="best")}
    condt = best[("hopper-medium", "condt")]
    assert condt["values"] == [1500.0, 1600.0, 1700.0] and condt["n"] == 3
    assert condt["p_vs_dt"] == pytest.approx(A.welch_t_test([1500, 1600, 1700], [1000, 1100, 1200]))
    assert condt["paper_mean"] == 2403 and condt["sources"] == ["generated:ars-seed0"]
    assert ("pen", "dt_rot") not in rows and ("breakout", "dt") not in rows
    assert len(rows) == 45

    adroit = A.aggregate_table(runs, "adroit")
    assert len(adroit) == 13 and adroit[-1]["dataset"] == "pen" and adroit[-1]["variant"] == "dt_rot"
    assert (adroit[-1]["in_paper"], adroit[-1]["paper_mean"], adroit[-1]["mean"]) == (False, None, 5.0)


def test_aggregate_table_normalized_scores():
    rows = A.aggregate_table([run("hopper-medium", "dt", 0, [1500.0])], "gym", score="normalized")
    r = rows[0]
    assert r["mean"] == pytest.approx(normalized_score("hopper-medium", 1500.0))
    assert r["paper_mean"] == pytest.approx(normalized_score("hopper-medium", 2097))
    assert r["paper_se"] == pytest.approx(100 * 38.9 / (3234.3 + 20.272305))
    given = A.aggregate_table([run("hopper-medium", "dt", 0, [1.0], normalized_history=[42.0])], "gym",
                              score="normalized")
    assert given[0]["mean"] == 42.0


def test_overhead_table_minutes_and_gain():
    runs = [run("hopper-medium", "dt", 0, [], total_seconds=600.0),
            run("hopper-medium", "dt", 1, [], total_seconds=1200.0),
            run("hopper-medium", "condt", 0, [], total_seconds=1800.0, pretrain_steps=100),
            run("hopper-medium", "condt", 1, [], total_seconds=1800.0, pretrain_steps=0)]
    rows = {(r["dataset"], r["variant"]): r for r in A.aggregate_table(runs, "overhead")}
    assert len(rows) == 16 * 5
    dt, pre, par = (rows[("hopper-medium", c)] for c in ("dt", "condt_pretrain", "condt"))
    assert (dt["mean"], dt["n"], dt["paper_mean"]) == (15.0, 2, 145)
    assert (pre["mean"], pre["gain_pct"], pre["paper_gain_pct"]) == (30.0, 100.0, 59.31)
    assert (par["mean"], par["gain_pct"], par["paper_gain_pct"]) == (30.0, 100.0, 13.10)
    assert rows[("pong", "condt")]["paper_mean"] is None and not rows[("pong", "condt")]["in_paper"]


# -- verdicts -----------------------------------------------------------------------------------
def _rows_with(condt_values, dt_values, dataset="hopper-medium"):
    runs = [run(dataset, "dt", s, [v]) for s, v in enumerate(dt_values)]
    runs += [run(dataset, "condt", s, [v]) for s, v in enumerate(condt_values)]
    return A.aggregate_table(runs, "gym")


def _verdict(rows, dataset="hopper-medium"):
    return next(v for v in A.verdicts(rows) if v["dataset"] == dataset)


def test_verdicts_one_sided_welch():
    assert len(A.verdicts(A.aggregate_table([], "gym"))) == 9
    v = _verdict(_rows_with([2400, 2410, 2390], [2090, 2100, 2110]))
    two_sided = A.welch_t_test([2400, 2410, 2390], [2090, 2100, 2110])
    assert v["verdict"] == "reproduced" and v["p_value"] == pytest.approx(two_sided / 2)
    assert "ConDT > DT on hopper-medium: reproduced (p = " in v["text"]
    assert _verdict(_rows_with([2090, 2100, 2110], [2400, 2410, 2390]))["verdict"] == "not reproduced"
    assert _verdict(_rows_with([2100, 2500, 1900], [2000, 2400, 2100]))["verdict"] == "inconclusive"
    assert _verdict(_rows_with([2400], [2000]))["verdict"] == "inconclusive"  # one seed: no test
    assert _verdict(_rows_with([2400, 2500], []))["verdict"] == "no data"
    assert _verdict(_rows_with([], []))["paper_p"] < 0.05  # the paper's own hopper-medium claim


def test_average_gains_mean_of_relative_gains():
    runs = [run("hopper-medium", "dt", 0, [100.0]), run("hopper-medium", "condt", 0, [120.0]),
            run("walker2d-medium", "dt", 0, [200.0]), run("walker2d-medium", "condt", 0, [200.0])]
    gym = A.average_gains(A.aggregate_table(runs, "gym"))
    assert gym == [{"table": "gym", "variant": "condt", "than": "dt", "paper_pct": 10.0, "ours_pct": 10.0,
                    "datasets_used": 2, "datasets_total": 9}]


# -- budgets ------------------------------------------------------------------------------------
def _b(steps, episodes=10, pretrain=0, fidelity="paper"):
    return Budget(fidelity, steps, pretrain, episodes)


def test_a_budget_is_text_only_at_the_edges():
    budget = Budget("reference", 3000, 200, 10)
    assert budget.key() == "reference/3000/200/10" and Budget.parse(budget.key()) == budget
    assert budget.main == MainBudget.parse("reference/3000/10") and budget.main.key() == "reference/3000/10"
    assert budget.total_steps == 3200 and budget.size == (3200, 10, 200)
    assert A.parse_selector("auto") == "auto" and A.parse_selector("unknown") == "unknown"
    assert A.parse_selector("paper/300/10") == MainBudget("paper", 300, 10)
    for bad in ("paper/300", "paper/x/10", "/300/10"):
        with pytest.raises(ValueError, match="not of the form fidelity/steps/episodes"):
            A.parse_selector(bad)
    with pytest.raises(ValueError, match="parse_selector"):  # text past the edge is a mistake
        A.aggregate_table([run("hopper-medium", "dt", 0, [1.0], budget=budget)], "gym", budget="paper/300/10")


def test_a_cell_never_averages_two_budgets_and_auto_takes_the_largest_with_two_seeds():
    runs = [run("hopper-medium", "dt", s, [100.0 + s], budget=_b(300)) for s in range(3)]
    runs += [run("hopper-medium", "dt", s, [900.0 + s], budget=_b(30_000)) for s in range(2)]
    runs += [run("hopper-medium", "dt", 9, [5000.0], budget=_b(90_000))]  # one seed only
    cell = next(r for r in A.aggregate_table(runs, "gym") if r["dataset"] == "hopper-medium"
                and r["variant"] == "dt")
    assert cell["n"] == 2 and cell["mean"] == 900.5 and cell["budget"]["steps"] == 30_000
    assert cell["budget"]["fraction"] == pytest.approx(0.3) and cell["budget"]["short"]
    assert "30,000 steps, 10 eval episodes (30 % of the paper's 100,000 steps)" == cell["budget"]["label"]
    assert [(o["budget"]["steps"], o["n"]) for o in cell["other_budgets"]] == [(90_000, 1), (300, 3)]
    picked = next(r for r in A.aggregate_table(runs, "gym", budget=MainBudget.parse("paper/300/10"))
                  if r["dataset"] == "hopper-medium" and r["variant"] == "dt")
    assert picked["n"] == 3 and picked["mean"] == 101.0
    assert [b["key"] for b in A.table_budgets(runs, "gym")] == ["paper/90000/10", "paper/30000/10",
                                                                 "paper/300/10"]


def test_cells_of_different_budgets_are_not_compared_and_short_budgets_are_named():
    runs = [run("hopper-medium", "dt", s, [100.0 + s], budget=_b(300)) for s in range(3)]
    runs += [run("hopper-medium", "condt", s, [500.0 + s], budget=_b(3000, pretrain=100)) for s in range(3)]
    rows = A.aggregate_table(runs, "gym")
    condt = next(r for r in rows if r["dataset"] == "hopper-medium" and r["variant"] == "condt")
    assert condt["p_vs_dt"] is None and condt["budget"]["pretrain_steps"] == 100
    v = next(v for v in A.verdicts(rows) if v["dataset"] == "hopper-medium" and v["than"] == "dt"
             and v["better"] == "condt")
    assert v["verdict"] == "inconclusive" and not v["same_budget"] and "different budgets" in v["text"]
    # same main budget (ConDT's pre-training apart): compared, and the verdict says "short budget"
    runs += [run("hopper-medium", "dt", s, [100.0 + s], budget=_b(3000)) for s in range(3)]
    rows = A.aggregate_table(runs, "gym")
    v = next(v for v in A.verdicts(rows) if v["dataset"] == "hopper-medium" and v["than"] == "dt"
             and v["better"] == "condt")
    assert v["verdict"] == "reproduced" and v["short_budget"] and "short budget (1.6 % of" in v["text"]
    assert A.paper_protocol("hopper-medium", "condt") == (200_000, 100)
    assert A.paper_protocol("hopper-medium", "dt") == (100_000, 100)


def test_a_sweep_that_changes_the_recipe_gets_cells_of_its_own_never_the_presets():
    from condt.config import RunConfig, recipe_overrides

    # budget fields leave the recipe alone; anything else (an ablation switch, a model size) does not
    assert recipe_overrides({"train": {"steps": 3000, "pretrain_steps": 3000, "warmup_steps": 300},
                             "eval": {"episodes": 10, "every": 1000}, "device": "cpu"}) == ()
    ablation = {"train": {"steps": 3000, "pretrain_freeze_return": True}, "model.n_layer": 2}
    assert recipe_overrides(ablation) == ("model.n_layer=2", "train.pretrain_freeze_return=true")
    cfg = RunConfig(variant="condt", dataset="hopper-medium", train={"steps": 3000, "pretrain_steps": 3000},
                    eval={"episodes": 10})
    plain, changed = Budget.of(cfg, {"train": {"steps": 3000}}), Budget.of(cfg, ablation)
    assert plain.key() == "paper/3000/3000/10" and plain.recipe_id == ""
    assert changed.key().startswith("paper/3000/3000/10/r") and changed != plain
    assert Budget.parse(changed.key()) == changed and MainBudget.parse(changed.main.key()) == changed.main
    assert A.parse_selector(changed.main.key()) == changed.main
    # the ablation's runs, though larger, never enter the preset's cell, and never its comparisons
    runs = [run("hopper-medium", "condt", s, [100.0 + s], budget=_b(1000, pretrain=1000)) for s in range(3)]
    runs += [run("hopper-medium", "dt", s, [50.0], budget=_b(1000)) for s in range(3)]
    runs += [run("hopper-medium", "condt", s, [900.0 + s], budget=changed) for s in range(3)]
    rows = A.aggregate_table(runs, "gym")
    cell = next(r for r in rows if r["dataset"] == "hopper-medium" and r["variant"] == "condt")
    assert cell["mean"] == 101.0 and cell["budget"]["recipe"] == [] and cell["budget"]["recipe_id"] is None
    other = cell["other_budgets"][0]["budget"]
    assert other["recipe_id"] == changed.recipe_id
    assert other["label"].endswith("; recipe changed: model.n_layer=2, train.pretrain_freeze_return=true")
    # asked for by its key: the ablation alone, with no DT of its recipe to be compared with
    asked = next(r for r in A.aggregate_table(runs, "gym", budget=changed.main)
                 if r["dataset"] == "hopper-medium" and r["variant"] == "condt")
    assert asked["mean"] == 901.0 and asked["p_vs_dt"] is None
    # a cell with nothing but the changed recipe shows it, labelled
    only = [r for r in runs if r.budget == changed]
    alone = next(r for r in A.aggregate_table(only, "gym") if r["dataset"] == "hopper-medium"
                 and r["variant"] == "condt")
    assert alone["mean"] == 901.0 and "recipe changed" in alone["budget"]["label"]
    # the paper-vs-reference comparison takes the presets' own recipes only
    changed_ref = Budget("reference", 1000, 1000, 10, "r0000beef")
    ref = [run("hopper-medium", "condt", s, [300.0 + s], budget=changed_ref) for s in range(3)]
    assert A.preset_comparisons(runs + ref, "gym") == []
    ref = [run("hopper-medium", "condt", s, [300.0 + s], budget=Budget("reference", 1000, 1000, 10))
           for s in range(3)]
    [both] = A.preset_comparisons(runs + ref, "gym")
    assert both["paper"]["mean"] == 101.0 and both["reference"]["mean"] == 301.0


def test_learning_curves_average_the_cells_runs_at_each_step_they_all_evaluated():
    runs = [run("hopper-medium", "dt", s, [100.0 + s, 200.0 + 3 * s], budget=_b(300),
                eval_steps=[150, 300]) for s in range(3)]
    runs += [run("hopper-medium", "condt", 0, [10.0, 20.0, 30.0], budget=_b(300), eval_steps=[100, 200, 300]),
             run("hopper-medium", "condt", 1, [12.0, 22.0], budget=_b(300), eval_steps=[100, 200])]
    runs += [run("hopper-medium", "dt", 0, [9e9], budget=_b(30_000), eval_steps=[30_000])]  # one seed
    runs += [run("pong", "dt", 0, [1.0], budget=_b(300), eval_steps=[300])]  # not Table 1
    (entry,) = A.learning_curves(runs, "gym")
    assert entry["dataset"] == "hopper-medium"
    dt, condt = entry["variants"]
    assert dt["variant"] == "dt" and dt["n"] == 3 and dt["steps"] == [150, 300]
    assert dt["mean"] == pytest.approx([101.0, 203.0])
    assert dt["se"][1] == pytest.approx(np.std([200, 203, 206], ddof=1) / math.sqrt(3))
    assert dt["budget"]["steps"] == 300
    # a step counts only where every seed of the cell evaluated
    assert condt["steps"] == [100, 200] and condt["mean"] == pytest.approx([11.0, 21.0])
    normalised = A.learning_curves(runs, "gym", "normalized")[0]["variants"][0]
    assert normalised["mean"][0] == pytest.approx(np.mean([normalized_score("hopper-medium", 100.0 + s)
                                                           for s in range(3)]))
    with pytest.raises(ValueError, match="result tables"):
        A.learning_curves(runs, "overhead")
