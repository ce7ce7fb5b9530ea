"""What the results pages read: the paper's tables, the figures' data and metric histories.

Tables and the t-SNE exports come from the numbers the database keeps for every finished run
(results pages never wait on MLflow); curves are MLflow metric histories read on demand through
`service.mlflow_reader`, or, for a run imported from another instance, the histories its bundle
brought (`service.bundles.store`). Every table cell says how many of its runs were imported and
from which bundles (``imported``), and the commits its runs ran at (``commits``: each run's own
MLflow ``git_sha`` tag, an imported run's as its bundle recorded it).
"""

from __future__ import annotations

from typing import Any

from sqlalchemy import or_, select
from sqlalchemy.orm import Session, selectinload, undefer

from condt import mlflow_names as names
from condt import paper, tables
from condt.data.catalog import DOMAINS
from condt.records import Budget, RunRecord
from condt.tables.cells import table_commits
from service import mlflow_reader
from service.bundles import store as bundles
from service.jsonsafe import clean
from service.models import TERMINAL_STATUSES, Run
from service.sweeps import require_run


def mlflow_problem() -> str | None:
    """Why the curves are empty just now (MLflow unreachable), if they are."""
    return mlflow_reader.mlflow_problem()


def _history(session: Session, run: Run, name: str) -> list[dict[str, Any]]:
    """[{step, value}] of one metric of `run`: from MLflow, or from its bundle if imported."""
    if run.origin is not None:
        return bundles.imported_history(session, run.id, name)
    if run.mlflow_run_id is None:
        return []
    return mlflow_reader.metric_history(run.mlflow_run_id, name, final=run.status in TERMINAL_STATUSES)


def metric_history(session: Session, run_id: int, name: str) -> list[dict[str, Any]]:
    """[{step, value}] of one metric from MLflow (empty before the run logged it)."""
    return _history(session, require_run(session, run_id), name)


def run_metrics(session: Session, run_id: int) -> dict[str, list[dict[str, Any]]]:
    run = require_run(session, run_id)
    if run.origin is not None:
        return bundles.imported_metrics(session, run_id)
    if run.mlflow_run_id is None:
        return {}
    final = run.status in TERMINAL_STATUSES
    return {name: mlflow_reader.metric_history(run.mlflow_run_id, name, final=final)
            for name in mlflow_reader.metric_names(run.mlflow_run_id)}


def run_embedding_export(session: Session, run_id: int) -> dict[str, Any] | None:
    """The run's embeddings.json (Fig. 4 data), once it has finished."""
    return clean(require_run(session, run_id).embeddings)


# -- paper tables and figures --------------------------------------------------------------------
def _finished_runs(session: Session, sweep_id: int | None = None) -> list[Run]:
    """The runs the paper tables average: finished ones (not early-stopped), and none of a
    search's (their configurations differ within a cell: the search's own page ranks them)."""
    query = select(Run).where(Run.status == "succeeded", Run.config_index.is_(None)).options(
        undefer(Run.eval_history), undefer(Run.normalized_history), undefer(Run.config),
        undefer(Run.resolved_config), selectinload(Run.sweep))
    if sweep_id is not None:
        query = query.where(Run.sweep_id == sweep_id)
    return list(session.scalars(query.order_by(Run.finished_at, Run.id)))


def run_record(run: Run, probe_history: dict[str, list[tuple[int, float]]] | None = None,
               commit: str | None = None) -> RunRecord:
    """A run as `condt.tables` reads it, with its budget: built here, once, from the row. Its
    commit: an imported run's from its bundle (the source's MLflow tag), else `commit` (this
    instance's MLflow tag, `mlflow_reader.run_commit`)."""
    cfg = run.run_config
    resolved = not cfg.unresolved()  # a run stored unresolved (by an older version): budget unknown
    return RunRecord(
        dataset=run.dataset, variant=run.variant, seed=run.seed, eval_history=run.eval_history or [],
        normalized_history=run.normalized_history or [],
        eval_steps=cfg.evaluation_steps() if resolved else [],
        budget=Budget.of(cfg, run.sweep.config) if resolved else None,
        pretrain_steps=cfg.train.pretrain_steps or 0,
        total_seconds=run.total_seconds, dataset_source=run.dataset_source,
        target_return=cfg.eval.target_return, probe_history=probe_history or {}, run_id=run.id,
        origin=run.origin.get("bundle") if run.origin else None,
        commit=mlflow_reader.recorded_commit(run.origin.get("commit")) if run.origin else commit)


def _records(session: Session, sweep_id: int | None) -> list[RunRecord]:
    """The finished runs as table records, each with its state-probe histories (the summary's
    metrics, `mlflow_names.PROBE_SUMMARY_METRICS`) and the commit it ran at: from MLflow, cached
    once a run has ended, or from an imported run's bundle."""
    runs = _finished_runs(session, sweep_id)
    origins = [r.id for r in runs if r.origin is not None]
    imported = {name: bundles.imported_histories(session, origins, name)
                for name in names.PROBE_SUMMARY_METRICS}
    out = []
    for run in runs:
        probes: dict[str, list[tuple[int, float]]] = {}
        for name in names.PROBE_SUMMARY_METRICS:
            if run.origin is not None:
                points = imported[name].get(run.id, [])
            elif run.mlflow_run_id:
                points = mlflow_reader.metric_history(run.mlflow_run_id, name, final=True)
            else:
                points = []
            probes[name] = [(p["step"], p["value"]) for p in points]
        commit = (mlflow_reader.run_commit(run.mlflow_run_id, final=True)
                  if run.origin is None and run.mlflow_run_id else None)
        out.append(run_record(run, probes, commit))
    return out


def results_table(session: Session, table: str, view: str = "last", score: str = "return", *,
                  sweep_id: int | None = None, budget: str = tables.AUTO_BUDGET,
                  preset: str = "auto") -> dict[str, Any]:
    """Table 1 (gym), 2 (atari), 3 (adroit) or 7 (overhead): every cell the paper reports, ours
    (mean, SE over training seeds, Welch p against DT) beside the paper's, and a verdict per claim.
    Each cell averages runs of one budget (`budget`: "auto", the largest with 2+ seeds, or a key
    of ``budgets``). Later runs of the same (dataset, variant, seed, budget) replace earlier ones.
    ``commits`` lists the commits the cells' runs ran at, with their counts (each row has its own)."""
    if table not in paper.TABLE_NAMES:
        raise ValueError(f"unknown table '{table}'; tables: {', '.join(paper.TABLE_NAMES)}")
    records = _records(session, sweep_id)
    selector = tables.parse_selector(budget)
    rows = tables.aggregate_table(records, table, view, score, selector, preset)  # type: ignore[arg-type]
    sources: dict[str, set[str]] = {}
    for row in rows:
        sources.setdefault(row["dataset"], set()).update(row.get("sources") or [])
    return clean({"table": table, "title": paper.TABLE_TITLES[table], "view": view, "score": score,
                  "budget": budget, "budgets": tables.table_budgets(records, table),
                  "preset": preset, "rows": rows, "verdicts": tables.verdicts(rows),
                  "preset_comparisons": [] if table == "overhead" else
                  tables.preset_comparisons(records, table, view, score),  # type: ignore[arg-type]
                  "sources": {d: sorted(s) for d, s in sources.items() if s},
                  "commits": table_commits(rows)})


def learning_curves(session: Session, table: str, score: str = "return", *,
                    sweep_id: int | None = None, budget: str = tables.AUTO_BUDGET,
                    preset: str = "auto") -> list[dict[str, Any]]:
    """Per dataset of the table, each variant's evaluation over main steps as mean +- SE over
    seeds, from the runs the table's cells average (`condt.tables.learning_curves`)."""
    records = [run_record(r) for r in _finished_runs(session, sweep_id)]
    return clean(tables.learning_curves(records, table, score, tables.parse_selector(budget),
                                        preset))  # type: ignore[arg-type]


def probe_curves(session: Session, table: str, *, sweep_id: int | None = None,
                 budget: str = tables.AUTO_BUDGET, preset: str = "auto") -> list[dict[str, Any]]:
    """Per dataset, each variant's state-information probe over steps, mean +- SE over seeds."""
    return clean(tables.probe_curves(_records(session, sweep_id), table, tables.parse_selector(budget),
                                     preset))


def _figure_runs(session: Session, dataset: str | None) -> list[Run]:
    query = select(Run).where(Run.status.in_(("succeeded", "running")),
                              or_(Run.mlflow_run_id.is_not(None), Run.origin.is_not(None))
                              ).options(undefer(Run.config), undefer(Run.resolved_config))
    if dataset is not None:
        query = query.where(Run.dataset == dataset)
    return list(session.scalars(query.order_by(Run.id)))


def similarity_curves(session: Session, dataset: str | None = None) -> list[dict[str, Any]]:
    """Fig. 3: each run's positive/negative cosine similarity over training steps."""
    out = []
    for run in _figure_runs(session, dataset):
        positive = _history(session, run, names.SIMILARITY_POSITIVE)
        negative = _history(session, run, names.SIMILARITY_NEGATIVE)
        if not positive and not negative:
            continue
        out.append({"run_id": run.id, "variant": run.variant, "dataset": run.dataset, "seed": run.seed,
                    "loss": run.run_config.contrastive.loss, "positive": positive,
                    "negative": negative, "imported": run.origin})
    return clean(out)


def tsne_exports(session: Session, dataset: str | None = None) -> list[dict[str, Any]]:
    """Fig. 4: the t-SNE of each finished run's state-action embeddings."""
    query = select(Run).where(Run.status == "succeeded", Run.embeddings.is_not(None)
                              ).options(undefer(Run.embeddings))
    if dataset is not None:
        query = query.where(Run.dataset == dataset)
    out = []
    for run in session.scalars(query.order_by(Run.id)):
        e = run.embeddings or {}
        if not e.get("x"):
            continue
        out.append({"run_id": run.id, "variant": run.variant, "dataset": run.dataset, "seed": run.seed,
                    "x": e["x"], "y": e["y"], "buckets": e.get("buckets", []),
                    "quality": e.get("quality"), "imported": run.origin})
    return clean(out)


def imported_bundles(session: Session) -> list[dict[str, Any]]:
    """The results bundles imported here, newest first (`service.bundles.store.list_bundles`)."""
    return bundles.list_bundles(session)


def dataset_choices() -> list[dict[str, Any]]:
    """Every registry dataset with availability and source, gym first, then Atari, Adroit."""
    from condt.data.registry import available_datasets

    order = {d: i for i, d in enumerate(DOMAINS)}
    rows = available_datasets()
    return clean(sorted(rows, key=lambda r: order.get(r["domain"], len(order))))
