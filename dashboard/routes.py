"""The dashboard's pages. `service/app.py` mounts `router`; every page reads its data through
`service.sweeps` and `service.results` (docs/service-contract.md), never the database or MLflow
directly.

Pages are server-rendered Jinja2; `static/dashboard.js` draws the plotly figures (plotly.min.js
served from the plotly package, never a CDN), polls the API for live progress and submits the
sweep form to ``POST /api/sweeps`` so its errors are the API's own 422 messages; the results
pages' and the sweeps page's upload control posts a bundle file to ``POST /api/bundles`` the same
way, with the same token.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any, Literal

from fastapi import APIRouter, Depends, HTTPException, Query, Request
from fastapi.responses import FileResponse, HTMLResponse, Response
from fastapi.templating import Jinja2Templates

from condt import mlflow_names, paper
from condt.config import VARIANT_LABELS, RunConfig, is_contrastive
from condt.data.catalog import DATASETS
from condt.records import BUDGET_PATTERN
from condt.tables import Score, View
from condt.tracking import tracking_uri
from dashboard import figures, form, tables
from service import results, sweeps
from service.api.deps import get_session
from service.search import runs as search_runs

HERE = Path(__file__).resolve().parent
STATIC = HERE / "static"
STATIC_FILES = {"dashboard.css": "text/css", "dashboard.js": "text/javascript"}


def _controller_problem(request: Request) -> dict[str, Any]:
    """Every page says so when runs cannot start (Ray unreachable, the scheduler failed), and
    when MLflow did not answer the page's reads (its curves are then empty)."""
    scheduler = getattr(request.app.state, "scheduler", None)
    return {"controller_problem": scheduler.problem() if scheduler is not None else None,
            "mlflow_problem": results.mlflow_problem()}


templates = Jinja2Templates(directory=str(HERE / "templates"), context_processors=[_controller_problem])
templates.env.filters.update(fmt=tables.fmt, fmt_p=tables.fmt_p, label=figures.variant_label,
                             source=tables.describe_source)
templates.env.globals.update(VARIANT_LABELS=VARIANT_LABELS, TABLE_TITLES=paper.TABLE_TITLES,
                             VIEW_LABELS=tables.VIEW_LABELS, SCORE_LABELS=tables.SCORE_LABELS,
                             LIVE_METRICS=tables.LIVE_METRICS)

router = APIRouter(include_in_schema=False)
BUDGET_KEY = re.compile(BUDGET_PATTERN)


# -- the service, through its query functions only ----------------------------------------------
Session = Depends(get_session)  # the service's own session per request


def _page(request: Request, name: str, status_code: int = 200, **context: Any) -> HTMLResponse:
    return templates.TemplateResponse(request, name, context, status_code=status_code)


def _not_found(request: Request, what: str) -> HTMLResponse:
    return _page(request, "not_found.html", status_code=404, what=what)


def _figure(fig, fig_id: str, label: str, empty_text: str | None = None) -> dict[str, Any]:
    return {"id": fig_id, "json": figures.figure_json(fig), "label": label,
            "empty": not figures.has_points(fig), "empty_text": empty_text}


# -- static assets ------------------------------------------------------------------------------
@router.get("/static/plotly.min.js")
def plotly_js() -> FileResponse:
    """The plotly package's own plotly.min.js (offline machines: the CDN never loads here)."""
    import plotly

    path = Path(plotly.__file__).resolve().parent / "package_data" / "plotly.min.js"
    return FileResponse(path, media_type="text/javascript",
                        headers={"Cache-Control": "public, max-age=86400"})


@router.get("/static/dashboard/{name}")
def static_file(name: str) -> FileResponse:
    if name not in STATIC_FILES:  # a fixed list: nothing outside static/ can be named
        raise HTTPException(404, f"no static file '{name}'")
    return FileResponse(STATIC / name, media_type=STATIC_FILES[name],
                        headers={"Cache-Control": "no-cache"})


# -- sweeps ---------------------------------------------------------------------------------------
@router.get("/", response_class=HTMLResponse)
def sweeps_page(request: Request, session=Session) -> HTMLResponse:
    return _page(request, "sweeps.html", sweeps=sweeps.list_sweeps(session), nav="sweeps",
                 bundles=results.imported_bundles(session))


@router.get("/sweeps/rows", response_class=HTMLResponse)
def sweeps_rows(request: Request, session=Session) -> HTMLResponse:
    """The live part of `/`, re-fetched by the page when `/api/sweeps` changes."""
    return _page(request, "_sweeps_rows.html", sweeps=sweeps.list_sweeps(session))


@router.get("/sweeps/new", response_class=HTMLResponse)
def new_sweep_page(request: Request, preset: str | None = None) -> HTMLResponse:
    from service.core.config import get_settings

    groups = form.dataset_groups(results.dataset_choices())
    presets = form.presets(groups) + form.sweep_file_presets(get_settings().resolved_sweeps_dir())
    return _page(request, "sweep_new.html", nav="new", variants=form.variant_choices(),
                 groups=groups, presets=presets, presets_json=json.dumps(presets),
                 initial_preset=preset if any(p["id"] == preset for p in presets) else None,
                 budget_fields=form.BUDGET_FIELDS, paper_budget=form.paper_budget(),
                 fidelities=form.fidelity_choices())


@router.get("/sweeps/{sweep_id}", response_class=HTMLResponse)
def sweep_page(request: Request, sweep_id: int, session=Session) -> HTMLResponse:
    sweep = sweeps.get_sweep(session, sweep_id)
    if sweep is None:
        return _not_found(request, f"sweep {sweep_id}")
    result_tables = sorted({DATASETS[d].domain for d in sweep.get("datasets") or [] if d in DATASETS},
                           key=paper.RESULT_TABLES.index)
    return _page(request, "sweep.html", sweep=sweep, nav="sweeps", result_tables=result_tables,
                 **_search_context(session, sweep))


def _search_context(session, sweep: dict[str, Any]) -> dict[str, Any]:
    """A search sweep's ranked configurations and parallel-coordinates plot (none for a grid)."""
    found = search_runs.search_results(session, sweep["id"]) if sweep.get("search") else None
    if found is None:
        return {"search": None}
    fig = _figure(figures.search_figure(found), "search-plot", "parallel coordinates of the search",
                  "No configuration has a result yet: the plot fills in as runs finish.")
    # `figures` makes base.html load plotly.min.js
    return {"search": found, "search_figure": fig, "figures": [fig], "best_seeds": search_runs.BEST_SEEDS}


@router.get("/sweeps/{sweep_id}/search", response_class=HTMLResponse)
def sweep_search(request: Request, sweep_id: int, session=Session) -> HTMLResponse:
    """The live search section of a sweep page, re-fetched when `/api/sweeps/{id}/search` changes."""
    sweep = sweeps.get_sweep(session, sweep_id)
    if sweep is None:
        return _not_found(request, f"sweep {sweep_id}")
    return _page(request, "_search.html", sweep=sweep, **_search_context(session, sweep))


@router.get("/sweeps/{sweep_id}/live", response_class=HTMLResponse)
def sweep_live(request: Request, sweep_id: int, session=Session) -> HTMLResponse:
    sweep = sweeps.get_sweep(session, sweep_id)
    if sweep is None:
        return _not_found(request, f"sweep {sweep_id}")
    return _page(request, "_sweep_live.html", sweep=sweep)


# -- runs -----------------------------------------------------------------------------------------
def _run_config(run: dict[str, Any]) -> RunConfig:
    return RunConfig.model_validate(run.get("config") or {})


def _run_figures(run: dict[str, Any], metrics: dict[str, list[dict]], export: dict | None,
                 cfg: RunConfig | None = None) -> list[dict]:
    cfg = cfg or _run_config(run)
    curve = figures.run_similarity_curve(run, metrics, cfg.contrastive.loss)
    shade = lambda fig: figures.mark_pretraining(fig, cfg.train.pretrain_steps)  # noqa: E731
    out = [_figure(figures.eval_figure(metrics), "fig-eval", "evaluation return over training steps"),
           _figure(shade(figures.loss_figure(metrics)), "fig-loss", "training losses over steps"),
           _figure(shade(figures.similarity_figure([curve], "positive", "Positive cosine similarity")),
                   "fig-sim-pos", "positive cosine similarity over steps"),
           _figure(shade(figures.similarity_figure([curve], "negative", "Negative cosine similarity")),
                   "fig-sim-neg", "negative cosine similarity over steps")]
    e = {"run_id": run["id"], "variant": run["variant"], "dataset": run["dataset"],
         "seed": run["seed"], **(export or {})}
    e["buckets"] = e.get("buckets") or e.get("bucket_ids") or []
    out.append(_figure(figures.tsne_figure(e), "fig-tsne", "t-SNE of state-action embeddings",
                       "No embedding export yet: a run writes it when it finishes "
                       "(eval.export_embeddings)."))
    out.append(_figure(shade(figures.probe_figure(metrics)), "fig-probe",
                       "state-information probe over steps",
                       "No probe points yet: a run measures them at its start, after pre-training "
                       "and at every evaluation."))
    return out


def _state_information(metrics: dict[str, list[dict]], cfg: RunConfig) -> dict[str, Any]:
    from condt.state_probe import state_information_summary

    histories = {name: [(p["step"], p["value"]) for p in points] for name, points in metrics.items()
                 if name.startswith(mlflow_names.PROBE_STATE_PREFIX)}
    return state_information_summary(histories, cfg.train.pretrain_steps or 0)


@router.get("/runs/{run_id}", response_class=HTMLResponse)
def run_page(request: Request, run_id: int, session=Session) -> HTMLResponse:
    run = sweeps.get_run(session, run_id)
    if run is None:
        return _not_found(request, f"run {run_id}")
    metrics = results.run_metrics(session, run_id)
    export = results.run_embedding_export(session, run_id)
    cfg = _run_config(run)
    config = run.get("config") or {}
    sections = {"run": {k: v for k, v in config.items() if not isinstance(v, dict)},
                **{k: v for k, v in config.items() if isinstance(v, dict)}}
    return _page(request, "run.html", run=run, nav="sweeps", export=export,
                 figures=_run_figures(run, metrics, export, cfg), config_sections=sections,
                 state_info=_state_information(metrics, cfg), eval_cfg=cfg.eval,
                 rtg_scale=cfg.train.rtg_scale,
                 tracking_uri=tracking_uri(), asked_bc=cfg.contrastive.batch_size,
                 config_json=json.dumps(config, indent=2), source=tables.describe_source(
                     run.get("dataset_source") or ""), contrastive=is_contrastive(run["variant"]))


@router.get("/runs/{run_id}/figures")
def run_figures(run_id: int, session=Session) -> Response:
    """The run page's figures as JSON, re-fetched while the run is live."""
    run = sweeps.get_run(session, run_id)
    if run is None:
        raise HTTPException(404, f"run {run_id} does not exist")
    figs = _run_figures(run, results.run_metrics(session, run_id),
                        results.run_embedding_export(session, run_id))
    body = "{" + ",".join(f'"{f["id"]}":{f["json"]}' for f in figs) + "}"
    return Response(body, media_type="application/json")


# -- Tables 1-3 and 7 ---------------------------------------------------------------------------
def _budget(budget: str) -> str:
    """A budget key from the page's query, or "auto" for anything else (a stale link)."""
    return budget if BUDGET_KEY.match(budget) else "auto"


@router.get("/results/overhead", response_class=HTMLResponse)
def overhead_page(request: Request, budget: str = "auto", session=Session) -> HTMLResponse:
    result = results.results_table(session, "overhead", budget=_budget(budget))
    return _page(request, "overhead.html", result=result, grid=tables.pivot(result),
                 nav="overhead", title=result.get("title") or paper.TABLE_TITLES["overhead"],
                 average=paper.OVERHEAD_AVERAGE, budget=result.get("budget", "auto"),
                 budgets=result.get("budgets") or [], query="", bundles=results.imported_bundles(session))


PresetView = Literal["auto", "paper", "reference", "both", "difference"]
PRESET_LABELS = {"auto": "per cell", "paper": "paper", "reference": "reference (the authors' code)",
                 "both": "both", "difference": "difference"}


@router.get("/results/{table}", response_class=HTMLResponse)
def results_page(request: Request, table: Literal["gym", "atari", "adroit"],
                 view: View = "last", score: Score = "return", budget: str = "auto",
                 preset: PresetView = "auto", session=Session) -> HTMLResponse:
    if score == "normalized" and table not in tables.NORMALISABLE:
        score = "return"  # Atari is reported as raw returns (Table 2)
    # "both" shows the paper preset's table with the comparison below; "difference" the comparison
    shown = {"both": "paper", "difference": "paper"}.get(preset, preset)
    result = results.results_table(session, table, view=view, score=score, budget=_budget(budget),
                                   preset=shown)
    from condt.tables import average_gains

    curves = [_figure(figures.learning_curve_figure(entry, score), f"fig-curve-{entry['dataset']}",
                      f"learning curves on {entry['dataset']}")
              for entry in results.learning_curves(session, table, score, budget=_budget(budget),
                                                   preset=shown)]
    probes = []
    for name in (("paper", "reference") if preset in ("both", "difference") else (shown,)):
        probes += [_figure(figures.probe_curves_figure(entry), f"fig-probe-{name}-{entry['dataset']}",
                           f"state-information probe on {entry['dataset']} ({name} preset)")
                   for entry in results.probe_curves(session, table, budget=_budget(budget), preset=name)]

    return _page(request, "results.html", result=result, grid=tables.pivot(result), nav=table,
                 table=table, view=view, score=score, normalisable=table in tables.NORMALISABLE,
                 verdicts=tables.verdict_rows(result.get("verdicts") or []),
                 counts=tables.verdict_counts(result.get("verdicts") or []),
                 gains=[g for g in average_gains(result.get("rows") or []) if g["table"] == table]
                 if score == "return" else [],
                 title=result.get("title") or paper.TABLE_TITLES[table],
                 budget=result.get("budget", "auto"), budgets=result.get("budgets") or [],
                 query=f"view={view}&score={score}&" + (f"preset={preset}&" if preset != "auto" else ""),
                 figures=curves,
                 probe_figures=probes, preset=preset, preset_labels=PRESET_LABELS,
                 comparisons=result.get("preset_comparisons") or [],
                 bundles=results.imported_bundles(session))


# -- Fig. 3 and Fig. 4 --------------------------------------------------------------------------
def _choose_dataset(items: list[dict], dataset: str | None) -> tuple[list[str], str | None]:
    counts: dict[str, int] = {}
    for c in items:
        counts[c["dataset"]] = counts.get(c["dataset"], 0) + 1
    names = sorted(counts)
    if dataset in counts:
        return names, dataset
    return names, (max(names, key=lambda d: (counts[d], d)) if names else None)


@router.get("/figures/similarity", response_class=HTMLResponse)
def similarity_page(request: Request, dataset: str | None = Query(None), session=Session) -> HTMLResponse:
    curves = results.similarity_curves(session)
    names, chosen = _choose_dataset(curves, dataset)
    shown = [c for c in curves if c["dataset"] == chosen]
    figs = [] if not shown else [
        _figure(figures.similarity_figure(shown, "positive", "Fig. 3a: positive cosine similarity"),
                "fig3a", "positive cosine similarity over training steps, one line per run"),
        _figure(figures.similarity_figure(shown, "negative", "Fig. 3b: negative cosine similarity"),
                "fig3b", "negative cosine similarity over training steps, one line per run")]
    rows = [{**c, "label": figures.series_label(c["variant"], c.get("loss")),
             "last_pos": (c["positive"][-1]["value"] if c.get("positive") else None),
             "last_neg": (c["negative"][-1]["value"] if c.get("negative") else None)}
            for c in figures._series_order(shown)]
    return _page(request, "similarity.html", nav="fig3", datasets=names, dataset=chosen,
                 figures=figs, rows=rows)


@router.get("/figures/tsne", response_class=HTMLResponse)
def tsne_page(request: Request, dataset: str | None = Query(None), seed: int | None = Query(None),
              session=Session) -> HTMLResponse:
    exports = results.tsne_exports(session)
    names, chosen = _choose_dataset(exports, dataset)
    shown = [e for e in exports if e["dataset"] == chosen]
    seeds = sorted({int(e["seed"]) for e in shown})
    if seed not in seeds:
        seed = None
    picked = figures.pick_tsne_exports(shown, seed)
    lo, hi = figures.bucket_range(picked)
    figs = [_figure(figures.tsne_figure(e, lo, hi), f"fig4-{e['variant']}",
                    f"t-SNE of {figures.variant_label(e['variant'])}'s state-action embeddings")
            for e in picked]
    return _page(request, "tsne.html", nav="fig4", datasets=names, dataset=chosen, seeds=seeds,
                 seed=seed, figures=figs, exports=picked)

