"""The estimate of one sweep, step by step: the plan resolved (`runs`), each kind's rates
(`pricing.kind_rates`), the slots, the calibration, each run priced; each step returns what it
found to say, and the answer (`models.SweepEstimate`) carries those problems in that order."""

from __future__ import annotations

from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from condt.config import RunConfig
from condt.throughput import machine_id
from service.api.schemas.requests import SweepCreate
from service.core.config import get_settings
from service.estimate.calibration import calibrate
from service.estimate.datasets import Datasets
from service.estimate.measuring import measurer
from service.estimate.models import SweepEstimate
from service.estimate.pricing import KindRates, kind_rates, makespan, price_run, slots, warm_starts
from service.estimate.runs import resolve_runs
from service.models import ACTIVE_STATUSES, Run
from service.transitions import needs
from worker.ray_backend import Shape, shape_of


def _provisional_note(rates: KindRates) -> list[str]:
    if rates.provisional and rates.known:
        return [f"{len(rates.provisional)} of {len(rates.rates)} kinds of run are priced "
                "provisionally, from a measured kind scaled by FLOPs, until their own rates are "
                "measured"]
    return []


def _sharing_note(busy: bool, measuring: bool) -> list[str]:
    if busy and not measuring:
        return ["another dry run's kinds are being measured on this machine now: trials started "
                "before that ends share the cores with it and run slower than priced"]
    return []


def _warm_note(warm: list[bool], n_slots: int) -> list[str]:
    n = sum(warm[:n_slots])
    if not n:
        return []
    return [f"{n} of the first {min(n_slots, len(warm))} runs are priced as starting in a runner "
            "that is up now (an earlier sweep's): it exits after "
            f"{get_settings().worker_idle_s:g} s with nothing to run, and a run submitted after "
            "that starts a new one"]


def _shapes(configs: list[RunConfig], payload: SweepCreate, cluster: dict[str, Any] | None) -> list[Shape]:
    """The runners' shapes (`worker.ray_backend.shape_of`) of the reservations the scheduler will
    ask for the runs (`transitions.needs`, with the sweep's resources on this cluster)."""
    settings = get_settings()
    resources = payload.resources.model_dump(exclude_none=True) if payload.resources else None
    gpus = ((cluster or {}).get("resources") or {}).get("GPU", 0.0)
    return [shape_of(*needs(cfg, settings.cpus_per_run, resources, cluster_gpus=gpus,
                            gpus_per_run=settings.gpus_per_run)) for cfg in configs]


def estimate_sweep(session: Session, payload: SweepCreate,
                   cluster: dict[str, Any] | None = None, *, measure: bool = True) -> SweepEstimate:
    """Runs, steps, evaluation episodes and the estimated wall time of `payload` on this cluster
    (`cluster`: the scheduler's Ray description, with its resources). `measure=False` prices
    from the rates already stored and starts no measurement (one would compete with trials).
    Kinds not measured yet are priced provisionally by FLOPs from a measured kind of their group
    (`provisional`, per run and in `kinds_provisional`); every run's seconds are multiplied by
    the machine's `calibration` factor, learnt from its finished runs."""
    cpus_per_run = get_settings().cpus_per_run
    datasets = Datasets()  # each dataset looked up once, for the plan and the calibration
    plan = resolve_runs(payload, cpus_per_run, datasets)
    measurements = measurer()
    rates = kind_rates(plan, measurements, measure)
    n_slots, slot_problems = slots(cluster, plan.threads(cpus_per_run))
    calibration, calibration_problems = calibrate(session, cpus_per_run, measurements.book, datasets)
    # each slot's first run starts a runner process unless a runner of its shape is up already
    # (an earlier sweep's, until it has idled for CONDT_WORKER_IDLE_S); the later ones find their
    # slot's warm (the runs of a sweep share one shape, `worker.ray_backend`)
    warm = warm_starts(_shapes([run.config for run in plan.runs], payload, cluster),
                       (cluster or {}).get("warm_runners"), n_slots)
    priced = [price_run(run, r, calibration.factor, run.kind.key in rates.provisional, warm=warm[i])
              for i, run in enumerate(plan.runs) if (r := rates.rates[run.kind.key]) is not None]
    durations = [seconds for seconds, _ in priced]
    busy = measurements.busy()
    known = rates.known  # then every run is priced: `durations` are the runs' in order
    cpu_seconds = sum(d * run.kind.threads for d, run in zip(durations, plan.runs, strict=True)) \
        if known else 0.0
    ahead = session.scalar(select(func.count()).select_from(Run).where(Run.status.in_(ACTIVE_STATUSES)))
    return SweepEstimate(
        runs=len(plan.runs), runnable=sum(run.dataset.here for run in plan.runs),
        total_steps=sum(run.config.train.total_steps for run in plan.runs),
        eval_episodes=sum((run.config.eval.episodes or 0) * len(run.config.evaluation_steps())
                          for run in plan.runs),
        slots=n_slots, measuring=rates.measuring, kinds=len(rates.rates),
        kinds_measured=rates.measured, kinds_provisional=len(rates.provisional),
        provisional=bool(rates.provisional),
        measure_seconds_left=measurements.seconds_left() if rates.measuring else None,
        measuring_any=busy,
        wall_seconds=round(makespan(durations, n_slots), 1) if known else None,
        cpu_hours=round(cpu_seconds / 3600, 2) if known else None,
        calibration=calibration, queued_ahead=int(ahead or 0), machine=machine_id(),
        per_run=[row for _, row in priced],
        problems=[*plan.problems, *rates.problems, *slot_problems, *_provisional_note(rates),
                  *calibration_problems, *_warm_note(warm, n_slots),
                  *_sharing_note(busy, rates.measuring)])
