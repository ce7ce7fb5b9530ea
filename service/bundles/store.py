"""Imported bundles in the database: import, list, remove, and what the results pages read of
an imported run (its metric histories).

An import reads and checks the whole file first (`format.read`, `content.Payload.read`), then
adds the bundle, its sweeps, their runs and the runs' metric histories in one transaction: a
bundle is imported whole or not at all, and nothing is written to MLflow (an imported run's
histories are `BundleMetric` rows). Imported sweeps are read-only: their runs have ended, the
scheduler never looks at them (`is_imported`), and cancel and retry refuse them
(`service.sweeps`). Each run keeps where it came from in `Run.origin`, which every payload that
shows the run carries as ``imported``.
"""

from __future__ import annotations

from datetime import datetime, timezone
from typing import Any

from sqlalchemy import delete, func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from service.bundles import format
from service.bundles.content import ExportedRun, ExportedSweep, Payload
from service.bundles.export import describe_machine, iso, summary
from service.db import instance_id
from service.models import Bundle, BundleMetric, BundleSweep, Run, Sweep, utcnow
from service.sweeps import Conflict, NotFound


def _naive(moment: datetime | None) -> datetime | None:
    """A time as the database keeps it: naive UTC."""
    if moment is None or moment.tzinfo is None:
        return moment
    return moment.astimezone(timezone.utc).replace(tzinfo=None)


# -- import ---------------------------------------------------------------------------------------
def import_bundle(session: Session, data: bytes) -> dict[str, Any]:
    """Import the bundle file `data`: its sweeps become read-only sweeps of this instance.
    `format.BundleError` for a file that cannot be imported, Conflict for sweeps that are here
    already; in either case nothing has changed."""
    manifest, raw = format.read(data)
    payload = Payload.read(raw)
    here = instance_id(session)  # commits when first made: before anything is added
    _refuse_duplicates(session, payload, here)
    try:
        bundle = Bundle(name=payload.name, sha256=manifest["sha256"], format_version=manifest["version"],
                        source_instance=payload.source.instance, exported_at=_naive(payload.exported_at),
                        imported_at=utcnow(), size=len(data), summary=summary(raw))
        session.add(bundle)
        session.flush()
        for sweep in payload.sweeps:
            _add_sweep(session, bundle, payload, sweep)
        session.commit()
    except IntegrityError:  # the same sweep twice in the bundle, or imported meanwhile by another
        session.rollback()
        raise Conflict(f"bundle '{payload.name}' holds a sweep that is here already (or twice): nothing "
                       "was imported; GET /api/bundles lists what is here") from None
    except Exception:
        session.rollback()
        raise
    return get_bundle(session, bundle.id)  # type: ignore[return-value]


def _refuse_duplicates(session: Session, payload: Payload, here: str) -> None:
    if payload.source.instance == here:
        raise Conflict(f"bundle '{payload.name}' was exported from this instance ({here}): its sweeps are "
                       "here already")
    ids = [s.source_id for s in payload.sweeps]
    found = session.execute(select(BundleSweep.source_sweep_id, BundleSweep.sweep_id, Bundle.name,
                                   Bundle.id).join(Bundle, Bundle.id == BundleSweep.bundle_id).where(
        BundleSweep.source_instance == payload.source.instance,
        BundleSweep.source_sweep_id.in_(ids))).first()
    if found is not None:
        source_id, sweep_id, name, bundle_id = found
        raise Conflict(f"sweep {source_id} of instance {payload.source.instance} is here already, as sweep "
                       f"{sweep_id} from bundle '{name}' (id {bundle_id}): remove that bundle first "
                       f"(DELETE /api/bundles/{bundle_id}, or `condt results remove {bundle_id}`)")


def _origin(bundle: Bundle, payload: Payload) -> dict[str, Any]:
    return {"bundle_id": bundle.id, "bundle": bundle.name, "source_instance": payload.source.instance,
            "exported_at": iso(bundle.exported_at), "imported_at": iso(bundle.imported_at)}


def _add_sweep(session: Session, bundle: Bundle, payload: Payload, spec: ExportedSweep) -> None:
    sweep = Sweep(name=spec.name, created_at=_naive(spec.created_at), fidelity=spec.fidelity,
                  variants=spec.variants, datasets=spec.datasets, seeds=spec.seeds, config=spec.config,
                  search=spec.search, resources=spec.resources, cancelled_at=_naive(spec.cancelled_at))
    session.add(sweep)
    session.flush()
    base = _origin(bundle, payload) | {"source_sweep_id": spec.source_id}
    commits = sorted({r.commit for r in spec.runs if r.commit})
    machines = sorted({describe_machine(r.machine.model_dump()) for r in spec.runs
                       if any(r.machine.model_dump().values())})
    session.add(BundleSweep(sweep_id=sweep.id, bundle_id=bundle.id, source_instance=payload.source.instance,
                              source_sweep_id=spec.source_id,
                              origin=base | {"commits": commits, "machines": machines}))
    for run_spec in spec.runs:
        run = _run(sweep, run_spec, base)
        session.add(run)
        session.flush()
        if run_spec.mlflow is not None:
            session.add_all(BundleMetric(run_id=run.id, name=name, points=[list(p) for p in points])
                            for name, points in run_spec.mlflow.metrics.items())


def _run(sweep: Sweep, spec: ExportedRun, base: dict[str, Any]) -> Run:
    dataset = next((d for d in spec.mlflow.datasets if d.context in (None, "training")), None) \
        if spec.mlflow else None
    origin = base | {"source_run_id": spec.source_id, "commit": spec.commit,
                     "machine": spec.machine.model_dump(),
                     "machine_text": describe_machine(spec.machine.model_dump()),
                     "source_mlflow_run_id": spec.mlflow.run_id if spec.mlflow else None,
                     "dataset_digest": dataset.digest if dataset else None, "budget": spec.budget}
    fields = spec.model_dump(exclude={"source_id", "commit", "machine", "budget", "mlflow", "created_at",
                                      "started_at", "finished_at"})
    return Run(sweep_id=sweep.id, **fields, created_at=_naive(spec.created_at),
               started_at=_naive(spec.started_at), finished_at=_naive(spec.finished_at),
               checkpoint_dir="", mlflow_run_id=None, actor_name=None, origin=origin)


# -- list, show, remove -----------------------------------------------------------------------------
def _bundle_row(bundle: Bundle, sweeps: list[dict[str, Any]]) -> dict[str, Any]:
    s = bundle.summary or {}
    return {"id": bundle.id, "name": bundle.name, "sha256": bundle.sha256,
            "format_version": bundle.format_version, "source_instance": bundle.source_instance,
            "exported_at": iso(bundle.exported_at), "imported_at": iso(bundle.imported_at),
            "bytes": bundle.size, "exporter": s.get("exporter"), "commits": s.get("commits", []),
            "machines": s.get("machines", []), "budgets": s.get("budgets", []),
            "runs": sum(x["runs"] for x in sweeps), "sweeps": sweeps}


def _sweeps_of(session: Session, bundle_ids: list[int]) -> dict[int, list[dict[str, Any]]]:
    out: dict[int, list[dict[str, Any]]] = {i: [] for i in bundle_ids}
    rows = session.execute(
        select(BundleSweep.bundle_id, BundleSweep.sweep_id, BundleSweep.source_sweep_id, Sweep.name)
        .join(Sweep, Sweep.id == BundleSweep.sweep_id).where(BundleSweep.bundle_id.in_(bundle_ids))
        .order_by(BundleSweep.sweep_id)).all()
    counts = dict(session.execute(select(Run.sweep_id, func.count()).where(
        Run.sweep_id.in_([r.sweep_id for r in rows])).group_by(Run.sweep_id)).all())
    for bundle_id, sweep_id, source_id, name in rows:
        out[bundle_id].append({"id": sweep_id, "name": name, "source_id": source_id,
                               "runs": counts.get(sweep_id, 0)})
    return out


def list_bundles(session: Session) -> list[dict[str, Any]]:
    """Every imported bundle, newest first, with its sweeps (their ids here and at the source)."""
    bundles = session.scalars(select(Bundle).order_by(Bundle.id.desc())).all()
    sweeps = _sweeps_of(session, [b.id for b in bundles])
    return [_bundle_row(b, sweeps[b.id]) for b in bundles]


def get_bundle(session: Session, bundle_id: int) -> dict[str, Any] | None:
    bundle = session.get(Bundle, bundle_id)
    return None if bundle is None else _bundle_row(bundle, _sweeps_of(session, [bundle_id])[bundle_id])


def remove_bundle(session: Session, bundle_id: int) -> dict[str, Any]:
    """Delete an imported bundle with its sweeps, runs and histories, in one transaction."""
    shown = get_bundle(session, bundle_id)
    if shown is None:
        raise NotFound(f"bundle {bundle_id} does not exist (GET /api/bundles lists them)")
    sweep_ids = select(BundleSweep.sweep_id).where(BundleSweep.bundle_id == bundle_id)
    run_ids = select(Run.id).where(Run.sweep_id.in_(sweep_ids))
    try:
        session.execute(delete(BundleMetric).where(BundleMetric.run_id.in_(run_ids)))
        session.execute(delete(Run).where(Run.sweep_id.in_(sweep_ids))
                        .execution_options(synchronize_session=False))
        ids = [s["id"] for s in shown["sweeps"]]
        session.execute(delete(BundleSweep).where(BundleSweep.bundle_id == bundle_id))
        session.execute(delete(Sweep).where(Sweep.id.in_(ids)).execution_options(synchronize_session=False))
        session.execute(delete(Bundle).where(Bundle.id == bundle_id))
        session.commit()
    except Exception:
        session.rollback()
        raise
    session.expunge_all()
    return shown


# -- what the results pages read of imported runs ---------------------------------------------------
def _points(points: list[Any]) -> list[dict[str, Any]]:
    return [{"step": int(p[0]), "value": p[1]} for p in points]


def imported_history(session: Session, run_id: int, name: str) -> list[dict[str, Any]]:
    """[{step, value}] of one metric of an imported run (empty if it had none)."""
    points = session.scalar(select(BundleMetric.points).where(BundleMetric.run_id == run_id,
                                                              BundleMetric.name == name))
    return _points(points or [])


def imported_histories(session: Session, run_ids: list[int], name: str) -> dict[int, list[dict[str, Any]]]:
    """run id -> [{step, value}] of one metric, for several imported runs in one query."""
    rows = session.execute(select(BundleMetric.run_id, BundleMetric.points).where(
        BundleMetric.run_id.in_(run_ids), BundleMetric.name == name)).all() if run_ids else []
    return {run_id: _points(points) for run_id, points in rows}


def imported_metrics(session: Session, run_id: int) -> dict[str, list[dict[str, Any]]]:
    """Every metric's history of an imported run, by name."""
    rows = session.execute(select(BundleMetric.name, BundleMetric.points).where(
        BundleMetric.run_id == run_id).order_by(BundleMetric.name)).all()
    return {name: _points(points) for name, points in rows}

