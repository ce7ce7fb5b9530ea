"""Sweeps and runs in the database: submit, list, inspect, cancel, retry (docs/service-contract.md).

Every function takes a SQLAlchemy `Session` and returns plain JSON-able dicts. Mutations only
change the database; the scheduler makes Ray follow. A run's config is resolved once, at
submission, as `service.plan` lays the runs out (`condt.experiment.resolve_config` with the
dataset's facts): the run page shows the exact config and total steps before the run starts, and
the worker receives a config that needs nothing more. A run whose dataset is not available fails
at once with the ways to get it; a retry resolves it again.

An imported sweep (`service.bundles`) and its runs are read-only: every row says where they came
from (``imported``), and cancel and retry refuse them (409).
"""

from __future__ import annotations

from collections.abc import Callable
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, TypeVar

from sqlalchemy import select
from sqlalchemy.orm import Session, undefer
from sqlalchemy.orm.exc import StaleDataError

from condt.config import RunConfig
from condt.paths import condt_home
from service import mlflow_reader
from service.api.schemas.requests import SweepCreate
from service.core.config import get_settings
from service.db import instance_id
from service.jsonsafe import clean
from service.models import (
    ACTIVE_STATUSES,
    RUN_STATUSES,
    TERMINAL_STATUSES,
    BundleSweep,
    Run,
    Sweep,
    run_progress,
    utcnow,
)
from service.plan import add_runs, dataset_facts_or_problem, fidelities, plan_runs, resolve_run
from service.search.runs import advance
from service.search.searchers import planned_configurations, suggests_as_it_goes

T = TypeVar("T")


class NotFound(LookupError):
    """No such sweep, run or file (404)."""


class Conflict(RuntimeError):
    """The request does not fit the resource's state (409), e.g. retrying a running run."""


# -- shaping -------------------------------------------------------------------------------------
def _iso(dt: datetime | None) -> str | None:
    return None if dt is None else dt.replace(tzinfo=timezone.utc).isoformat()


# what a run row shows: selected as plain columns for lists (no ORM objects to build)
RUN_ROW_COLUMNS = (Run.id, Run.sweep_id, Run.variant, Run.dataset, Run.seed, Run.status, Run.step,
                   Run.total_steps, Run.latest_metrics, Run.mlflow_run_id, Run.error, Run.attempts,
                   Run.dataset_source, Run.created_at, Run.started_at, Run.finished_at,
                   Run.config_index, Run.params, Run.stop_reason, Run.stop_step, Run.origin)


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
        "config_index": run.config_index, "params": clean(run.params) if run.params else None,
        "stop_reason": run.stop_reason, "stop_step": run.stop_step,
        "imported": run.origin,  # None for a run of this instance
    }


def sweep_status(statuses: list[str], cancelled: bool, pending: int = 0) -> str:
    """queued until a run starts; running while any run is active or a search has runs still to
    make (`pending`); then succeeded if every run did (or was stopped early by the search),
    cancelled if the sweep was cancelled, else failed."""
    pending = 0 if cancelled else pending
    if not statuses and not pending:
        return "succeeded"
    active = [s for s in statuses if s in ACTIVE_STATUSES]
    if active or pending:
        started = "running" in active or len(active) < len(statuses)
        return "running" if started else "queued"
    if all(s in ("succeeded", "stopped") for s in statuses):
        return "succeeded"
    return "cancelled" if cancelled else "failed"


def planned_runs(sweep: Sweep, made: int, imported: bool = False) -> int:
    """Runs the sweep has in all once its search has made every configuration (an imported
    sweep makes none)."""
    if imported or not suggests_as_it_goes(sweep.search) or sweep.cancelled_at is not None:
        return made
    per_config = len(sweep.variants) * len(sweep.datasets) * len(sweep.seeds) * len(fidelities(sweep))
    return max(made, planned_configurations(sweep.search) * per_config)


def _sweep_row(sweep: Sweep, runs: list[tuple[str, float]],
               imported: dict[str, Any] | None = None) -> dict[str, Any]:
    counts = {s: 0 for s in RUN_STATUSES}
    for status, _ in runs:
        counts[status] += 1
    done = sum(1.0 if status in TERMINAL_STATUSES else p for status, p in runs)
    planned = planned_runs(sweep, len(runs), imported is not None)
    return {
        "id": sweep.id, "name": sweep.name, "created_at": _iso(sweep.created_at),
        "status": sweep_status([s for s, _ in runs], sweep.cancelled_at is not None, planned - len(runs)),
        "fidelity": sweep.fidelity, "variants": list(sweep.variants), "datasets": list(sweep.datasets),
        "seeds": list(sweep.seeds), "counts": counts, "progress": done / planned if planned else 1.0,
        "n_runs": len(runs), "search": sweep.search, "planned_runs": planned,
        "imported": imported,  # where an imported sweep came from; None for this instance's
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
def imported_sweeps(session: Session) -> dict[int, dict[str, Any]]:
    """sweep id -> where it came from, for every imported sweep."""
    return dict(session.execute(select(BundleSweep.sweep_id, BundleSweep.origin)).all())


def is_imported(sweep_id: Any):
    """A SQL condition on a column of sweep ids: the sweep was imported. The scheduler's queries
    leave imported sweeps out with it, so it keeps no state about their ids, which a later sweep
    may reuse once their bundle is removed."""
    return sweep_id.in_(select(BundleSweep.sweep_id))


def _refuse_imported(session: Session, sweep_id: int, what: str) -> None:
    imported = session.get(BundleSweep, sweep_id)
    if imported is not None:
        o = imported.origin
        raise Conflict(f"{what} is read-only: imported from bundle '{o.get('bundle')}' "
                       f"(id {o.get('bundle_id')}), it ran on another instance; submit a new sweep to "
                       "run it here")


def list_sweeps(session: Session) -> list[dict[str, Any]]:
    sweeps = session.scalars(select(Sweep).order_by(Sweep.id.desc())).all()
    per_sweep: dict[int, list[tuple[str, float]]] = {s.id: [] for s in sweeps}
    rows = session.execute(select(Run.sweep_id, Run.status, Run.step, Run.total_steps)).all()
    for sweep_id, status, step, total in rows:
        per_sweep.setdefault(sweep_id, []).append((status, run_progress(status, step, total)))
    imported = imported_sweeps(session)
    return [_sweep_row(s, per_sweep[s.id], imported.get(s.id)) for s in sweeps]


def get_sweep(session: Session, sweep_id: int) -> dict[str, Any] | None:
    sweep = session.get(Sweep, sweep_id)
    if sweep is None:
        return None
    runs = session.execute(select(*RUN_ROW_COLUMNS).where(Run.sweep_id == sweep_id).order_by(Run.id)).all()
    imported = session.get(BundleSweep, sweep_id)
    row = _sweep_row(sweep, [(r.status, run_progress(r.status, r.step, r.total_steps)) for r in runs],
                     imported.origin if imported is not None else None)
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
    if not run.checkpoint_dir:  # an imported run: its checkpoints stayed where it ran
        return []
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


def require_run(session: Session, run_id: int) -> Run:
    run = session.get(Run, run_id)
    if run is None:
        raise NotFound(f"run {run_id} does not exist")
    return run


def run_file(session: Session, run_id: int, relative: str) -> Path:
    """A file of the run's checkpoint directory. Never anything outside it, nor outside
    $CONDT_HOME or the checkpoint root: `..`, absolute paths and symlinks that lead out are
    NotFound."""
    run = require_run(session, run_id)
    if not run.checkpoint_dir:
        raise NotFound(f"run {run_id} has no files here: it was imported, its checkpoints stayed "
                       "where it ran")
    try:
        roots = [condt_home().resolve(), get_settings().resolved_checkpoint_root().resolve()]
        base = Path(run.checkpoint_dir).resolve()
        target = (base / relative).resolve()
    except (OSError, ValueError, RuntimeError):
        raise NotFound(f"no file '{relative}' in run {run_id}") from None
    inside = any(base.is_relative_to(root) for root in roots)
    if not (inside and target.is_relative_to(base) and target.is_file()):
        raise NotFound(f"no file '{relative}' in run {run_id}")
    return target


def _default_name(payload: SweepCreate) -> str:
    seeds = f"{len(payload.seeds)} seed{'s' if len(payload.seeds) > 1 else ''}"
    return f"{', '.join(payload.variants)} on {', '.join(payload.datasets)} x {seeds}"[:200]


def submit_sweep(session: Session, payload: SweepCreate) -> dict[str, Any]:
    """Store the sweep and its runs, each with its resolved config (`queued`), or `failed` with
    the reason where its dataset is not available; the body of POST /api/sweeps' 201. A grid or
    random search stores every configuration's runs now; an Optuna search its first
    configurations (`service.search.runs.advance`)."""
    planned = plan_runs(payload)
    instance_id(session)  # made (and committed) before anything is added
    search = payload.search.model_dump() if payload.search is not None else None
    sweep = Sweep(name=payload.name or _default_name(payload), fidelity="+".join(payload.fidelities()),
                  variants=list(payload.variants), datasets=list(payload.datasets),
                  seeds=list(payload.seeds), config=payload.config, search=search,
                  resources=payload.resources.model_dump(exclude_none=True) if payload.resources else None)
    session.add(sweep)
    runs = add_runs(session, sweep, planned)
    runs += advance(session, sweep)  # an Optuna search's first configurations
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
        _refuse_imported(session, sweep_id, f"sweep {sweep_id}")
        now = utcnow()
        sweep.cancelled_at = sweep.cancelled_at or now
        for run in session.scalars(select(Run).where(Run.sweep_id == sweep_id,
                                                     Run.status.in_(ACTIVE_STATUSES))):
            run.status, run.finished_at = "cancelled", now

    _with_retries(session, cancel)
    return get_sweep(session, sweep_id)  # type: ignore[return-value]


def retry_run(session: Session, run_id: int) -> dict[str, Any]:
    """A failed or cancelled run goes back to `queued`; it resumes from its checkpoint into the
    same MLflow run."""
    def retry() -> None:
        run = require_run(session, run_id)
        _refuse_imported(session, run.sweep_id, f"run {run_id}")
        if run.status not in ("failed", "cancelled", "stopped"):
            raise Conflict(f"run {run_id} is {run.status}; only failed, cancelled or stopped runs "
                           "can be retried" + (" (submit a new sweep to run it again)"
                                               if run.status == "succeeded" else ""))
        if run.resolved_config is None:  # its dataset was missing: perhaps it is here now
            facts = dataset_facts_or_problem(run.dataset)
            if isinstance(facts, str):
                raise Conflict(f"run {run_id} cannot start: {facts}")
            resolve_run(run, RunConfig.model_validate(run.config), facts)
        run.status, run.error, run.error_detail, run.stop_reason = "queued", None, None, None
        run.stop_step = None
        run.failures, run.actor_name, run.finished_at = 0, None, None

    _with_retries(session, retry)
    return get_run(session, run_id)  # type: ignore[return-value]


