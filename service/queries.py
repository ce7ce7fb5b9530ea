"""What the dashboard and the REST routes read and do (docs/service-contract.md).

Every function takes a SQLAlchemy `Session` and returns plain JSON-able dicts (non-finite floats
become ``None``). Mutations (`submit_sweep`, `cancel_sweep`, `retry_run`) only change the
database; the scheduler makes Ray follow.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, TypeVar

from sqlalchemy import select
from sqlalchemy.orm import Session, undefer
from sqlalchemy.orm.exc import StaleDataError

from condt import analysis, paper
from condt.config import RunConfig, flatten
from condt.data.catalog import DOMAINS
from condt.paths import condt_home, runs_dir
from service import mlflow_reader
from service.core.config import get_settings
from service.db import instance_id
from service.models import (
    ACTIVE_STATUSES,
    RUN_STATUSES,
    TERMINAL_STATUSES,
    Run,
    Sweep,
    run_progress,
    utcnow,
)
from service.schemas import SweepCreate

T = TypeVar("T")


class NotFound(LookupError):
    """No such sweep, run or file (404)."""


class Conflict(RuntimeError):
    """The request does not fit the resource's state (409), e.g. retrying a running run."""


# -- shaping -------------------------------------------------------------------------------------
def clean(value: Any) -> Any:
    """JSON-safe: NaN and infinities become None, recursively."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [clean(v) for v in value]
    return value


def _iso(dt: datetime | None) -> str | None:
    return None if dt is None else dt.replace(tzinfo=timezone.utc).isoformat()


# what a run row shows: selected as plain columns for lists (no ORM objects to build)
RUN_ROW_COLUMNS = (Run.id, Run.sweep_id, Run.variant, Run.dataset, Run.seed, Run.status, Run.step,
                   Run.total_steps, Run.latest_metrics, Run.mlflow_run_id, Run.error, Run.attempts,
                   Run.dataset_source, Run.created_at, Run.started_at, Run.finished_at)


def run_row(run: Any) -> dict[str, Any]:
    """A run (ORM object or a row of `RUN_ROW_COLUMNS`) as the API and dashboard show it."""
    return {
        "id": run.id, "sweep_id": run.sweep_id, "variant": run.variant, "dataset": run.dataset,
        "seed": run.seed, "status": run.status, "step": run.step, "total_steps": run.total_steps,
        "progress": run_progress(run.status, run.step, run.total_steps),
        "latest_metrics": clean(run.latest_metrics or {}),
        "mlflow_run_id": run.mlflow_run_id, "error": run.error, "attempts": run.attempts,
        "dataset_source": run.dataset_source, "created_at": _iso(run.created_at),
        "started_at": _iso(run.started_at), "finished_at": _iso(run.finished_at),
    }


def sweep_status(statuses: list[str], cancelled: bool) -> str:
    """queued until a run starts; running while any run is active; then succeeded if every run
    did, cancelled if the sweep was cancelled, else failed."""
    if not statuses:
        return "succeeded"
    active = [s for s in statuses if s in ACTIVE_STATUSES]
    if active:
        return "queued" if len(active) == len(statuses) and "running" not in active else "running"
    if all(s == "succeeded" for s in statuses):
        return "succeeded"
    return "cancelled" if cancelled else "failed"


def _sweep_row(sweep: Sweep, runs: list[tuple[str, float]]) -> dict[str, Any]:
    counts = {s: 0 for s in RUN_STATUSES}
    for status, _ in runs:
        counts[status] += 1
    done = sum(1.0 if status in TERMINAL_STATUSES else p for status, p in runs)
    return {
        "id": sweep.id, "name": sweep.name, "created_at": _iso(sweep.created_at),
        "status": sweep_status([s for s, _ in runs], sweep.cancelled_at is not None),
        "fidelity": sweep.fidelity, "variants": list(sweep.variants), "datasets": list(sweep.datasets),
        "seeds": list(sweep.seeds), "counts": counts, "progress": done / len(runs) if runs else 1.0,
        "n_runs": len(runs),
    }


def _with_retries(session: Session, fn: Callable[[], T], tries: int = 5) -> T:
    """Run a read-modify-commit; a concurrent write by the scheduler (optimistic version check)
    makes it start over on fresh rows."""
    for attempt in range(tries):
        try:
            result = fn()
            session.commit()
            return result
        except StaleDataError:
            session.rollback()
            session.expire_all()
            if attempt == tries - 1:
                raise
    raise AssertionError("unreachable")


# -- sweeps and runs -----------------------------------------------------------------------------
def list_sweeps(session: Session) -> list[dict[str, Any]]:
    sweeps = session.scalars(select(Sweep).order_by(Sweep.id.desc())).all()
    per_sweep: dict[int, list[tuple[str, float]]] = {s.id: [] for s in sweeps}
    rows = session.execute(select(Run.sweep_id, Run.status, Run.step, Run.total_steps)).all()
    for sweep_id, status, step, total in rows:
        per_sweep.setdefault(sweep_id, []).append((status, run_progress(status, step, total)))
    return [_sweep_row(s, per_sweep[s.id]) for s in sweeps]


def get_sweep(session: Session, sweep_id: int) -> dict[str, Any] | None:
    sweep = session.get(Sweep, sweep_id)
    if sweep is None:
        return None
    runs = session.execute(select(*RUN_ROW_COLUMNS).where(Run.sweep_id == sweep_id).order_by(Run.id)).all()
    row = _sweep_row(sweep, [(r.status, run_progress(r.status, r.step, r.total_steps)) for r in runs])
    return row | {"config": sweep.config, "runs": [run_row(r) for r in runs]}


def _mlflow_url(run_id: str | None) -> str | None:
    from condt.tracking import tracking_uri

    base = get_settings().mlflow_ui_url
    uri = tracking_uri()
    if base is None and uri.startswith(("http://", "https://")):
        base = uri
    if base is None or run_id is None:
        return None
    try:
        return f"{base.rstrip('/')}/#/experiments/{mlflow_reader.experiment_id(run_id)}/runs/{run_id}"
    except Exception:
        return None


def _checkpoint_files(run: Run) -> list[str]:
    base = Path(run.checkpoint_dir)
    if not base.is_dir():
        return []
    return sorted(str(p.relative_to(base)) for p in base.rglob("*") if p.is_file())


def get_run(session: Session, run_id: int) -> dict[str, Any] | None:
    run = session.get(Run, run_id, options=[undefer(Run.config), undefer(Run.resolved_config),
                                            undefer(Run.error_detail)])
    if run is None:
        return None
    return run_row(run) | {
        "config": run.resolved_config or run.config, "config_resolved": run.resolved_config is not None,
        "mlflow_url": _mlflow_url(run.mlflow_run_id), "failures": run.failures,
        "resumed_from_step": run.resumed_from_step, "worker": run.worker,
        "error_detail": run.error_detail, "checkpoint_files": _checkpoint_files(run),
    }


def _require_run(session: Session, run_id: int) -> Run:
    run = session.get(Run, run_id)
    if run is None:
        raise NotFound(f"run {run_id} does not exist")
    return run


def metric_history(session: Session, run_id: int, name: str) -> list[dict[str, Any]]:
    """[{step, value}] of one metric from MLflow (empty before the run logged it)."""
    run = _require_run(session, run_id)
    if run.mlflow_run_id is None:
        return []
    return mlflow_reader.metric_history(run.mlflow_run_id, name,
                                        final=run.status in TERMINAL_STATUSES)


def run_metrics(session: Session, run_id: int) -> dict[str, list[dict[str, Any]]]:
    run = _require_run(session, run_id)
    if run.mlflow_run_id is None:
        return {}
    final = run.status in TERMINAL_STATUSES
    return {name: mlflow_reader.metric_history(run.mlflow_run_id, name, final=final)
            for name in mlflow_reader.metric_names(run.mlflow_run_id)}


def run_embedding_export(session: Session, run_id: int) -> dict[str, Any] | None:
    """The run's embeddings.json (Fig. 4 data), once it has finished."""
    return clean(_require_run(session, run_id).embeddings)


def run_file(session: Session, run_id: int, relative: str) -> Path:
    """A file of the run's checkpoint directory. Never anything outside it, nor outside
    $CONDT_HOME: `..`, absolute paths and symlinks that lead out are NotFound."""
    run = _require_run(session, run_id)
    try:
        home = condt_home().resolve()
        base = Path(run.checkpoint_dir).resolve()
        target = (base / relative).resolve()
    except (OSError, ValueError, RuntimeError):
        raise NotFound(f"no file '{relative}' in run {run_id}") from None
    if not (base.is_relative_to(home) and target.is_relative_to(base) and target.is_file()):
        raise NotFound(f"no file '{relative}' in run {run_id}")
    return target


def _default_name(payload: SweepCreate) -> str:
    seeds = f"{len(payload.seeds)} seed{'s' if len(payload.seeds) > 1 else ''}"
    return f"{', '.join(payload.variants)} on {', '.join(payload.datasets)} x {seeds}"[:200]


def _estimated_total(cfg: RunConfig) -> int | None:
    from condt.presets import resolve

    try:
        r = resolve(cfg)
        return int(r.train.pretrain_steps + r.train.steps)
    except Exception:  # the worker reports the exact number once it has loaded the data
        return None


def run_config(payload: SweepCreate, variant: str, dataset: str, seed: int) -> RunConfig:
    """One grid point's RunConfig: the sweep's overrides, plus a checkpoint interval when the
    overrides leave it unset, so that a run whose worker dies resumes from somewhere."""
    overrides = dict(payload.config)
    if "train.checkpoint_every" not in flatten(overrides):
        overrides["train.checkpoint_every"] = get_settings().checkpoint_every
    base = RunConfig(variant=variant, dataset=dataset, seed=seed, fidelity=payload.fidelity)
    return base.with_overrides(overrides)


def submit_sweep(session: Session, payload: SweepCreate) -> dict[str, Any]:
    """Store the sweep and its runs (all `queued`); the body of POST /api/sweeps' 201."""
    instance = instance_id(session)
    sweep = Sweep(name=payload.name or _default_name(payload), fidelity=payload.fidelity,
                  variants=list(payload.variants), datasets=list(payload.datasets),
                  seeds=list(payload.seeds), config=payload.config)
    session.add(sweep)
    runs = []
    for dataset in payload.datasets:
        for variant in payload.variants:
            for seed in payload.seeds:
                cfg = run_config(payload, variant, dataset, seed)
                run = Run(variant=variant, dataset=dataset, seed=seed, status="queued",
                          config=cfg.model_dump(mode="json"), total_steps=_estimated_total(cfg),
                          checkpoint_dir="", latest_metrics={})
                sweep.runs.append(run)
                runs.append(run)
    session.flush()
    for run in runs:
        run.checkpoint_dir = str(runs_dir() / "service" / instance / f"run-{run.id}")
    session.commit()
    return {"id": sweep.id, "name": sweep.name,
            "runs": [{"id": r.id, "variant": r.variant, "dataset": r.dataset, "seed": r.seed,
                      "status": r.status} for r in runs]}


def cancel_sweep(session: Session, sweep_id: int) -> dict[str, Any]:
    """Every queued or running run becomes `cancelled` now; the scheduler stops their Ray work
    (a cooperative stop with a checkpoint, then a kill after `cancel_grace_s`)."""
    def cancel() -> None:
        sweep = session.get(Sweep, sweep_id)
        if sweep is None:
            raise NotFound(f"sweep {sweep_id} does not exist")
        now = utcnow()
        sweep.cancelled_at = sweep.cancelled_at or now
        for run in session.scalars(select(Run).where(Run.sweep_id == sweep_id,
                                                     Run.status.in_(ACTIVE_STATUSES))):
            run.status, run.cancel_requested, run.finished_at = "cancelled", True, now

    _with_retries(session, cancel)
    return get_sweep(session, sweep_id)  # type: ignore[return-value]


def retry_run(session: Session, run_id: int) -> dict[str, Any]:
    """A failed or cancelled run goes back to `queued`; it resumes from its checkpoint into the
    same MLflow run."""
    def retry() -> None:
        run = _require_run(session, run_id)
        if run.status not in ("failed", "cancelled"):
            raise Conflict(f"run {run_id} is {run.status}; only failed or cancelled runs can be "
                           "retried" + (" (submit a new sweep to run it again)"
                                        if run.status == "succeeded" else ""))
        run.status, run.error, run.error_detail = "queued", None, None
        run.failures, run.cancel_requested, run.actor_name = 0, False, None
        run.finished_at = None

    _with_retries(session, retry)
    return get_run(session, run_id)  # type: ignore[return-value]


# -- paper tables and figures --------------------------------------------------------------------
def _pretrain_steps(run: Run) -> int:
    cfg = run.resolved_config or run.config
    return int((cfg.get("train") or {}).get("pretrain_steps") or 0)


def _finished_runs(session: Session, sweep_id: int | None = None) -> list[Run]:
    query = select(Run).where(Run.status == "succeeded").options(
        undefer(Run.eval_history), undefer(Run.normalized_history), undefer(Run.config),
        undefer(Run.resolved_config))
    if sweep_id is not None:
        query = query.where(Run.sweep_id == sweep_id)
    return list(session.scalars(query.order_by(Run.finished_at, Run.id)))


def run_record(run: Run) -> dict[str, Any]:
    """A run as `condt.analysis` reads it."""
    return {"dataset": run.dataset, "variant": run.variant, "seed": run.seed,
            "eval_history": run.eval_history or [], "normalized_history": run.normalized_history or [],
            "dataset_source": run.dataset_source, "time/total_seconds": run.total_seconds,
            "pretrain_steps": _pretrain_steps(run), "run_id": run.id}


def results_table(session: Session, table: str, view: str = "last", score: str = "return", *,
                  sweep_id: int | None = None) -> dict[str, Any]:
    """Table 1 (gym), 2 (atari), 3 (adroit) or 7 (overhead): every cell the paper reports, ours
    (mean, SE over training seeds, Welch p against DT) beside the paper's, and a verdict per claim.
    Later runs of the same (dataset, variant, seed) replace earlier ones."""
    if table not in paper.TABLE_NAMES:
        raise ValueError(f"unknown table '{table}'; tables: {', '.join(paper.TABLE_NAMES)}")
    records = [run_record(r) for r in _finished_runs(session, sweep_id)]
    rows = analysis.aggregate_table(records, table, view, score)  # type: ignore[arg-type]
    sources: dict[str, set[str]] = {}
    for row in rows:
        sources.setdefault(row["dataset"], set()).update(row.get("sources") or [])
    return clean({"table": table, "title": paper.TABLE_TITLES[table], "view": view, "score": score,
                  "rows": rows, "verdicts": analysis.verdicts(rows),
                  "sources": {d: sorted(s) for d, s in sources.items() if s}})


def _figure_runs(session: Session, dataset: str | None) -> list[Run]:
    query = select(Run).where(Run.status.in_(("succeeded", "running")), Run.mlflow_run_id.is_not(None)
                              ).options(undefer(Run.config), undefer(Run.resolved_config))
    if dataset is not None:
        query = query.where(Run.dataset == dataset)
    return list(session.scalars(query.order_by(Run.id)))


def similarity_curves(session: Session, dataset: str | None = None) -> list[dict[str, Any]]:
    """Fig. 3: each run's positive/negative cosine similarity over training steps."""
    out = []
    for run in _figure_runs(session, dataset):
        final = run.status in TERMINAL_STATUSES
        positive = mlflow_reader.metric_history(run.mlflow_run_id, "similarity/positive", final=final)
        negative = mlflow_reader.metric_history(run.mlflow_run_id, "similarity/negative", final=final)
        if not positive and not negative:
            continue
        cfg = run.resolved_config or run.config
        out.append({"run_id": run.id, "variant": run.variant, "dataset": run.dataset, "seed": run.seed,
                    "loss": (cfg.get("contrastive") or {}).get("loss"), "positive": positive,
                    "negative": negative})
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
                    "quality": e.get("quality")})
    return clean(out)


def dataset_choices() -> list[dict[str, Any]]:
    """Every registry dataset with availability and source, gym first, then Atari, Adroit."""
    from condt.data.registry import available_datasets

    order = {d: i for i, d in enumerate(DOMAINS)}
    rows = available_datasets()
    return clean(sorted(rows, key=lambda r: order.get(r["domain"], len(order))))
