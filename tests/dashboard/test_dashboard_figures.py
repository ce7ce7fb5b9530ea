"""The figure builders and table presentation, on contract-shaped dicts (no service needed)."""

from __future__ import annotations

import json

import pytest
from dashboard_fakes import FakeQueries

from dashboard import figures, tables


@pytest.fixture(scope="module")
def fake():
    return FakeQueries()


def test_similarity_figure_draws_one_line_per_run_and_one_legend_entry_per_variant_and_loss(fake):
    curves = fake.similarity_curves(None, "hopper-medium")
    fig = figures.similarity_figure(curves, "positive")
    assert len(fig.data) == len(curves)
    legend = sorted(t.name for t in fig.data if t.showlegend)
    assert legend == ["ConDT · L_SimRCRL", "DT"]  # DT trains without a contrastive loss
    by_name = {t.name: t.line.color for t in fig.data}
    assert len(set(by_name.values())) == 2
    neg = figures.similarity_figure(curves, "negative")
    first = figures._series_order(curves)[0]
    assert list(neg.data[0].y) == [p["value"] for p in sorted(first["negative"], key=lambda p: p["step"])]
    with pytest.raises(ValueError):
        figures.similarity_figure(curves, "both")


def test_rcrl_and_sim_rcrl_runs_of_condt_are_separate_series():
    pts = [{"step": 0, "value": 0.1}, {"step": 10, "value": 0.5}]
    curves = [{"run_id": i, "variant": "condt", "dataset": "breakout", "seed": 0, "loss": loss,
               "positive": pts, "negative": pts} for i, loss in enumerate(("sim_rcrl", "rcrl"))]
    names = {t.name for t in figures.similarity_figure(curves).data}
    assert names == {"ConDT · L_SimRCRL", "ConDT · L_RCRL"}


def test_tsne_panels_put_dt_first_on_one_colour_scale(fake):
    exports = fake.tsne_exports(None, "hopper-medium")
    picked = figures.pick_tsne_exports(exports)  # as the Fig. 4 page picks and draws them
    lo, hi = figures.bucket_range(picked)
    figs = [figures.tsne_figure(e, lo, hi) for e in picked]
    assert [f.data[0].hovertemplate for f in figs]  # one scatter per panel
    titles = [f.layout.title.text for f in figs]
    assert titles[0].startswith("DT on hopper-medium, seed 0") and titles[1].startswith("ConDT")
    assert "silhouette" in titles[1] and "kNN purity" in titles[1]
    assert {(f.data[0].marker.cmin, f.data[0].marker.cmax) for f in figs} == {(0.0, 9.0)}
    seed1 = figures.pick_tsne_exports(exports, seed=1)
    assert {e["seed"] for e in seed1} == {1}


def test_learning_curves_show_losses_and_eval_return_with_its_spread(fake):
    metrics = fake.run_metrics(None, 4)
    loss = figures.loss_figure(metrics)
    assert {t.name for t in loss.data} == {"L_DT (action loss)", "contrastive loss"}
    ev = figures.eval_figure(metrics)
    assert [t.name for t in ev.data] == ["± std over episodes", "mean episode return"]
    assert figures.has_points(ev)
    assert not figures.has_points(figures.eval_figure({}))


def test_figure_json_cannot_close_its_script_tag():
    fig = figures.loss_figure({"loss/</script><b>": [{"step": 1, "value": 1.0}]})
    text = figures.figure_json(fig)
    assert "</script>" not in text and "<" not in text
    assert json.loads(text)["data"][0]["name"] == "loss/</script><b>"


def test_pivot_keeps_the_papers_order_and_marks_the_best_cells(fake):
    grid = tables.pivot(fake.results_table(None, "gym"))
    assert grid["columns"] == ["dt", "dt_rot", "dt_prod", "condt_wo_prod", "condt"]
    first = grid["rows"][0]
    assert first["dataset"] == "hopper-medium"
    assert first["best"] == "condt"  # ours: ConDT 1300 vs DT 950
    assert first["best_paper"] == "condt"  # the paper: 2403 is the row's highest
    assert first["cells"]["dt"]["paper_mean"] == 2097
    assert first["sources"][0]["kind"] == "generated"
    assert grid["provenance"]["not_paper_data"]
    assert ([r["dataset"] for r in grid["rows"]][:3]
            == ["hopper-medium", "halfcheetah-medium", "walker2d-medium"])


def test_provenance_flags_a_row_that_pools_different_data():
    prov = tables.provenance({"hopper-medium": ["generated:ars-seed0", "d4rl:hopper-medium-v2.hdf5"],
                              "walker2d-medium": ["d4rl:walker2d-medium-v2.hdf5"]})
    assert prov["mixed"] == ["hopper-medium"]
    assert prov["kinds"] == ["D4RL", "generated"]


def test_numbers_print_like_the_paper():
    assert [tables.fmt(v) for v in (2097.0, 38.9, 13.6, 0.07, None, 704.2)] == [
        "2097", "38.9", "13.6", "0.07", "–", "704"]
    assert tables.fmt_p(0.0004) == "< 0.001" and tables.fmt_p(0.0123) == "0.012"
