"""A results bundle made from this instance's finished sweeps: each sweep's spec, each run's row
(config, status, evaluations, t-SNE export, times, worker) and its MLflow run's record (every
metric's history, tags, params, dataset inputs). Each run names the commit it ran at and the
machine it ran on from its own record, never the exporter's. Checkpoints and logged models stay
behind.

The payload is checked by the importer's own rules (`content.Payload.read`) before it is written:
a bundle this version could not import is never made.
"""

from __future__ import annotations

import socket
from datetime import datetime, timezone
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session, undefer

import service
from condt import mlflow_names as names
from condt.records import Budget
from condt.tracking import git_sha, tracking_uri
from service import mlflow_reader
from service.bundles import format
from service.bundles.content import Payload
from service.db import instance_id
from service.jsonsafe import clean
from service.mlflow_parent import payload as sweep_payload
from service.models import BundleSweep, Run, Sweep
from service.sweeps import Conflict, NotFound, get_sweep

ENDED = ("succeeded", "failed", "cancelled")
RUN_FIELDS = ("variant", "dataset", "seed", "status", "config", "resolved_config", "step", "total_steps",
              "latest_metrics", "error", "error_detail", "attempts", "failures", "resumed_from_step",
              "config_index", "params", "stop_reason", "stop_step", "worker", "dataset_source",
              "eval_history", "normalized_history", "total_seconds", "embeddings")
DEFERRED = (Run.config, Run.resolved_config, Run.error_detail, Run.eval_history, Run.normalized_history,
            Run.embeddings)


def iso(moment: datetime | None) -> str | None:
    """A stored (naive UTC) time as ISO 8601 with its offset."""
    return None if moment is None else moment.replace(tzinfo=timezone.utc).isoformat()


def export_bundle(session: Session, sweep_ids: list[int], name: str | None = None,
                  now: datetime | None = None) -> bytes:
    """The bundle file of `sweep_ids` (finished sweeps of this instance). NotFound for a sweep that
    does not exist; Conflict for one still running or one that was itself imported; RuntimeError
    when MLflow cannot give a run's record."""
    if not sweep_ids:
        raise ValueError("name at least one sweep to export")
    source = instance_id(session)
    sweeps = [_exportable(session, sweep_id) for sweep_id in dict.fromkeys(sweep_ids)]  # (sweep, status)
    moment = (now or datetime.now(timezone.utc)).astimezone(timezone.utc)
    default = "sweep " + ", ".join(str(s.id) for s, _ in sweeps) + f" of {source}"
    payload = {"name": (name or default)[:200], "exported_at": moment.isoformat(),
               "source": {"instance": source, "host": socket.gethostname(), "exporter_commit": git_sha(),
                          "condt_version": service.__version__},
               "sweeps": [_sweep(session, sweep, status) for sweep, status in sweeps]}
    payload = clean(payload)
    Payload.read(payload)
    return format.write(payload, summary(payload))


def _exportable(session: Session, sweep_id: int) -> tuple[Sweep, str]:
    sweep = session.get(Sweep, sweep_id)
    if sweep is None:
        raise NotFound(f"sweep {sweep_id} does not exist")
    imported = session.get(BundleSweep, sweep_id)
    if imported is not None:
        raise Conflict(f"sweep {sweep_id} was imported (from bundle '{imported.origin.get('bundle')}'): "
                       "bundles carry an instance's own runs; pass on the original bundle file instead")
    status = get_sweep(session, sweep_id)["status"]  # type: ignore[index]
    if status not in ENDED:
        raise Conflict(f"sweep {sweep_id} is {status}: only a finished sweep can be exported (wait for it, "
                       "or cancel it)")
    return sweep, status


def _sweep(session: Session, sweep: Sweep, status: str) -> dict[str, Any]:
    runs = session.scalars(select(Run).where(Run.sweep_id == sweep.id).order_by(Run.id)
                           .options(*(undefer(c) for c in DEFERRED))).all()
    return {"source_id": sweep.id, "name": sweep.name, "created_at": iso(sweep.created_at),
            "cancelled_at": iso(sweep.cancelled_at), "fidelity": sweep.fidelity,
            "variants": list(sweep.variants), "datasets": list(sweep.datasets), "seeds": list(sweep.seeds),
            "config": sweep.config or {}, "search": sweep.search, "resources": sweep.resources,
            "status": status,
            "payload": sweep_payload(sweep), "runs": [_run(run) for run in runs]}


def _run(run: Run) -> dict[str, Any]:
    record = _mlflow_record(run) if run.mlflow_run_id else None
    tags = (record or {}).get("tags", {})
    cfg = run.run_config
    return {"source_id": run.id, **{f: getattr(run, f) for f in RUN_FIELDS},
            "created_at": iso(run.created_at), "started_at": iso(run.started_at),
            "finished_at": iso(run.finished_at), "commit": tags.get(names.GIT_SHA),
            "machine": machine(run.worker, tags),
            "budget": None if cfg.unresolved() else Budget.of(cfg, run.sweep.config).key(),
            "mlflow": record}


def _mlflow_record(run: Run) -> dict[str, Any]:
    try:
        return mlflow_reader.full_record(run.mlflow_run_id)  # type: ignore[arg-type]
    except Exception as exc:
        raise RuntimeError(f"run {run.id}: MLflow at {tracking_uri()} could not give its run "
                           f"{run.mlflow_run_id} ({type(exc).__name__}: {str(exc)[:300]}); a bundle "
                           "needs every run's curves: export when MLflow answers") from None


def machine(worker: dict[str, Any] | None, tags: dict[str, str]) -> dict[str, Any]:
    """Where a run trained: the worker's host (its node is "<host>/<ray node id>"), the CPU (its
    model name, and its generation where the run recorded one: a virtual machine's "AMD EPYC" is
    Zen 3, 4 or 5) and the device its trainer reported (MLflow tags runtime.*, else the worker's
    runtime facts)."""
    worker = worker or {}
    runtime = worker.get("runtime") or {}
    node = worker.get("node")

    def fact(key: str) -> str | None:
        value = tags.get(names.runtime_tag(key), runtime.get(key))
        return None if value is None else str(value)

    cpu, generation = fact("cpu"), fact("cpu_generation")  # "AMD EPYC", "family 26 model 2"
    if cpu and generation:
        cpu = f"{cpu} {generation}"
    return {"host": str(node).split("/")[0] if node else None, "cpu": cpu,
            "cpu_isa": fact("cpu_isa"), "device": fact("device")}


def describe_machine(m: dict[str, Any]) -> str:
    """One line: 'host: CPU model (isa), device'."""
    cpu = m.get("cpu") or "unknown CPU"
    if m.get("cpu_isa"):
        cpu += f" ({m['cpu_isa']})"
    text = f"{cpu}, {m.get('device') or 'unknown device'}"
    return f"{m['host']}: {text}" if m.get("host") else text


def summary(payload: dict[str, Any]) -> dict[str, Any]:
    """What the manifest and the bundle's listing show: the sweeps, the runs' commits, machines
    and budgets (from the runs' own records) and the exporter."""
    runs = [r for s in payload["sweeps"] for r in s["runs"]]
    return {"name": payload["name"], "exported_at": payload["exported_at"],
            "source_instance": payload["source"]["instance"], "exporter": payload["source"],
            "sweeps": [{"source_id": s["source_id"], "name": s["name"], "status": s["status"],
                        "runs": len(s["runs"])} for s in payload["sweeps"]],
            "runs": len(runs), "commits": sorted({r["commit"] for r in runs if r.get("commit")}),
            "machines": sorted({describe_machine(r["machine"]) for r in runs if any(r["machine"].values())}),
            "budgets": sorted({r["budget"] for r in runs if r.get("budget")})}
