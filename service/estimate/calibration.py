"""This machine's calibration: the median, over its last CALIBRATION_RUNS finished runs
(succeeded in one attempt, their kind measured), of each run's wall seconds (started to
finished, as the scheduler records them) over the seconds the stored rates predict for it. It
carries what the timing of the kinds does not see: the controller, Ray's and MLflow's processes
sharing the cores. Each run's ratio is kept in the rate book, so it is computed once."""

from __future__ import annotations

import statistics
from datetime import timedelta
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from condt.config import RunConfig
from condt.throughput import rate_key
from service.db import INSTANCE_KEY
from service.estimate.datasets import Dataset, Datasets
from service.estimate.models import Calibration
from service.estimate.pricing import predicted
from service.estimate.rates import RateBook
from service.models import Meta, Run
from service.transitions import needs

CALIBRATION_RUNS = 20  # the recent finished runs whose wall time over its prediction is applied


def _finished_runs(session: Session) -> list[Any]:
    """The last CALIBRATION_RUNS runs that succeeded in one attempt, here, newest first: (id,
    dataset, started, finished, resolved config, worker record)."""
    return list(session.execute(
        select(Run.id, Run.dataset, Run.started_at, Run.finished_at, Run.resolved_config, Run.worker)
        .where(Run.status == "succeeded", Run.attempts <= 1, Run.started_at.is_not(None),
               Run.finished_at.is_not(None), Run.resolved_config.is_not(None),
               Run.origin.is_(None))  # an imported run ran on another machine
        .order_by(Run.finished_at.desc()).limit(CALIBRATION_RUNS)).all())


def _ratio(resolved: dict[str, Any], dataset: Dataset, wall: timedelta, book: RateBook,
           cpus_per_run: int, warm: bool = False) -> float | None:
    """A finished run's wall seconds over its predicted seconds (`warm`: it ran in a runner that
    had run a trial before); None where its kind is not measured or its dataset is not here any
    more."""
    cfg = RunConfig.model_validate(resolved)
    rates = book.get(rate_key(cfg, needs(cfg, cpus_per_run)[0], dataset.spec))
    if rates is None or not dataset.here:
        return None
    return round(wall.total_seconds() / predicted(cfg, rates, dataset.facts, warm)["total"], 4)


def calibrate(session: Session, cpus_per_run: int, book: RateBook,
              datasets: Datasets) -> tuple[Calibration, list[str]]:
    """The machine's calibration from the service's recent finished runs (their datasets looked
    up in `datasets`, the estimate's), kept in `book`; and the problem that says it applies."""
    instance = session.scalar(select(Meta.value).where(Meta.key == INSTANCE_KEY)) or "?"
    stored = {k: v for k, v in book.calibration_ratios().items() if k.startswith(instance + "/")}
    recent: dict[str, float] = {}
    for run_id, dataset, started, finished, resolved, worker in _finished_runs(session):
        name = f"{instance}/{run_id}"
        warm = ((worker or {}).get("process_trial") or 1) > 1  # priced as it started
        ratio = stored[name] if name in stored else _ratio(resolved, datasets[dataset],
                                                            finished - started, book, cpus_per_run,
                                                            warm)
        if ratio is not None:
            recent[name] = ratio
    if recent != stored:
        book.set_calibration(instance, recent)  # only the recent runs are kept
    if not recent:
        return Calibration(factor=1.0, runs=0), []
    calibration = Calibration(factor=round(statistics.median(recent.values()), 3), runs=len(recent))
    return calibration, [f"run times are multiplied by {calibration.factor:g}, the median of this "
                         f"machine's last {calibration.runs} finished runs' wall time over their "
                         "estimate"]
