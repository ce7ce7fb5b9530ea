"""A search sweep's runs in the database: the searchers and ASHA applied to rows.

* `advance`: an Optuna search is told of its finished configurations and asked for new ones,
  whose runs are added in the same transaction as the searcher's saved state (a restart either
  sees both or neither, so no configuration is made twice);
* `early_stop`: ASHA is given a running run's latest result and may stop it (status `stopped`,
  with the reason and step); its saved state changes in the run's own transaction;
* `search_results`: the configurations ranked by the mean +- SE of their runs' metric over seeds,
  and the body of a sweep that runs the best one with more seeds.
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from condt.config import flatten
from condt.tables import mean_se
from service.jsonsafe import clean
from service.models import ACTIVE_STATUSES, TERMINAL_STATUSES, Run, Sweep, utcnow
from service.plan import add_runs, fidelities, plan_configuration
from service.search.searchers import (
    DEFAULT_MAX_CONCURRENT,
    Suggester,
    planned_configurations,
    search_axes,
    suggests_as_it_goes,
)
from service.search.stopping import EarlyStopper, grace_period

BEST_SEEDS = 5  # "run the best with more seeds": the paper reports 3 seeds; 5 narrows the SE


def run_value(metric: str, latest_metrics: dict[str, Any] | None) -> float | None:
    """The run's result: its latest value of the metric (the final evaluation once it finished;
    the value it was stopped at when ASHA stopped it)."""
    value = (latest_metrics or {}).get(metric)
    return float(value) if isinstance(value, (int, float)) and math.isfinite(value) else None


def configuration_result(metric: str, runs: list[Any]) -> float | None:
    """What Optuna is told of a finished configuration: the mean of its runs' results (finished
    and early-stopped runs; failed ones have none)."""
    return mean_se(run_value(metric, r.latest_metrics) for r in runs
                   if r.status in ("succeeded", "stopped"))[0]


def needs_advance(sweep: Sweep) -> bool:
    return suggests_as_it_goes(sweep.search)


def advance(session: Session, sweep: Sweep) -> list[Run]:
    """Report the Optuna search's ended configurations and add the runs of new ones (at most
    `max_concurrent` configurations in flight, `num_samples` in all); nothing is committed."""
    if not needs_advance(sweep):
        return []
    search = sweep.search
    suggester = Suggester(search, sweep.searcher_state)
    by_config: dict[int, list[Run]] = defaultdict(list)
    for run in sweep.runs:
        if run.config_index is not None:
            by_config[run.config_index].append(run)
    changed = False
    for index, runs in sorted(by_config.items()):
        if index not in suggester.completed and all(r.status in TERMINAL_STATUSES for r in runs):
            suggester.complete(index, configuration_result(search["metric"], runs))
            changed = True
    made = max(by_config, default=-1) + 1
    new: list[Run] = []
    limit = search.get("max_concurrent") or DEFAULT_MAX_CONCURRENT
    if sweep.cancelled_at is None:
        while made < planned_configurations(search) and made - len(suggester.completed) < limit:
            params = suggester.suggest(made)
            if params is None:  # the searcher has nothing more to try
                break
            new += add_runs(session, sweep, plan_configuration(sweep, made, params))
            made += 1
            changed = True
    if changed:
        sweep.searcher_state = suggester.dump()
    return new


def search_finished(sweep: Sweep) -> bool:
    """Every configuration made and every run ended (or the sweep was cancelled)."""
    if any(r.status in ACTIVE_STATUSES for r in sweep.runs):
        return False
    if sweep.cancelled_at is not None or not needs_advance(sweep):
        return True
    made = len({r.config_index for r in sweep.runs if r.config_index is not None})
    return made >= planned_configurations(sweep.search)


@dataclass(frozen=True)
class Stop:
    reason: str
    main_step: int


def early_stop(run: Run, metrics: dict[str, float], metric_steps: dict[str, int]) -> Stop | None:
    """Give ASHA the run's latest value of the search metric; why and where, if it stops the run."""
    sweep = run.sweep
    search = sweep.search
    if not search or search.get("early_stop") != "asha" or run.config_index is None:
        return None
    metric = search["metric"]
    value, step = metrics.get(metric), metric_steps.get(metric)
    if value is None or step is None:
        return None
    cfg = run.run_config
    main_step = step - (cfg.train.pretrain_steps or 0)
    stopper = EarlyStopper(search, sweep.stopper_state)
    reason = stopper.consider(str(run.id), f"{run.variant}|{run.dataset}", main_step, float(value),
                              max_t=int(cfg.train.steps or 0),
                              grace_period=grace_period(search, cfg.evaluation_steps(), cfg.train.log_every))
    if stopper.changed:
        sweep.stopper_state = stopper.dump()
    return None if reason is None else Stop(reason, main_step)


def stop_configuration(session: Session, run: Run, stop: Stop) -> list[Run]:
    """ASHA stopped `run`: stop it and the other active seeds of its configuration on the same
    variant x dataset (a configuration is judged as a whole: ranking it by the seeds that happened
    to survive would favour it). The runs stopped; nothing is committed."""
    now = utcnow()
    run.status, run.stop_reason, run.stop_step, run.finished_at = "stopped", stop.reason, stop.main_step, now
    siblings = session.scalars(select(Run).where(
        Run.sweep_id == run.sweep_id, Run.config_index == run.config_index, Run.variant == run.variant,
        Run.dataset == run.dataset, Run.id != run.id, Run.status.in_(ACTIVE_STATUSES))).all()
    for other in siblings:
        pretrain = other.run_config.train.pretrain_steps or 0
        other.status, other.finished_at = "stopped", now
        other.stop_step = max(0, other.step - pretrain)
        other.stop_reason = f"stopped with run #{run.id}, a seed of the same configuration: {stop.reason}"
    return [run, *siblings]


# -- results ----------------------------------------------------------------------------------------
def _cell(variant: str, dataset: str, metric: str, runs: list[Run]) -> dict[str, Any]:
    finished = [r for r in runs if r.status == "succeeded"]
    stopped = [r for r in runs if r.status == "stopped"]
    values = [v for r in finished if (v := run_value(metric, r.latest_metrics)) is not None]
    mean, se, _ = mean_se(values)
    return {"variant": variant, "dataset": dataset, "mean": mean, "se": se, "n": len(values),
            "values": values,
            "stopped": len(stopped),
            "stopped_values": [v for r in stopped if (v := run_value(metric, r.latest_metrics)) is not None],
            "stopped_at": [r.stop_step for r in stopped],
            "failed": sum(r.status in ("failed", "cancelled") for r in runs),
            "active": sum(r.status in ACTIVE_STATUSES for r in runs),
            "run_ids": [r.id for r in runs]}


def search_results(session: Session, sweep_id: int, seeds: int = BEST_SEEDS) -> dict[str, Any] | None:
    """The search's configurations, best first (mode-aware; a configuration with no finished run
    last), each with its cells (variant x dataset: mean +- SE over seeds), and `best`: the body of a
    sweep that runs the best configuration as fixed config with `seeds` seeds."""
    sweep = session.get(Sweep, sweep_id)
    if sweep is None or not sweep.search:
        return None
    search = sweep.search
    metric, mode = search["metric"], search.get("mode", "max")
    runs = session.scalars(select(Run).where(Run.sweep_id == sweep_id, Run.config_index.is_not(None))
                           .order_by(Run.config_index, Run.id)).all()
    by_config: dict[int, list[Run]] = defaultdict(list)
    for run in runs:
        by_config[run.config_index].append(run)
    configurations = []
    for index, config_runs in by_config.items():
        cells: dict[tuple[str, str], list[Run]] = defaultdict(list)
        for run in config_runs:
            cells[(run.variant, run.dataset)].append(run)
        cell_rows = [_cell(v, d, metric, rs) for (v, d), rs in cells.items()]
        values = [x for c in cell_rows for x in c["values"]]
        mean, se, _ = mean_se(values)
        configurations.append({"index": index, "params": config_runs[0].params or {}, "cells": cell_rows,
                               "mean": mean, "se": se, "n": len(values), "rank": None})
    # ranked: configurations whose runs all finished (none stopped early), by their mean; after
    # them the early-stopped ones, by the values they had when stopped
    sign = -1.0 if mode == "max" else 1.0
    for c in configurations:
        c["complete"] = c["mean"] is not None and not any(cell["stopped"] for cell in c["cells"])
        stopped = [v for cell in c["cells"] for v in cell["stopped_values"]]
        c["value"] = c["mean"] if c["mean"] is not None else (mean_se(stopped)[0] if stopped else None)
    configurations.sort(key=lambda c: (not c["complete"], c["value"] is None,
                                       sign * (c["value"] or 0.0), c["index"]))
    for rank, c in enumerate((c for c in configurations if c["complete"]), start=1):
        c["rank"] = rank
    for c in configurations:
        del c["complete"]
    best = None
    if configurations and configurations[0]["rank"] == 1:
        top = configurations[0]
        params = ", ".join(f"{k}={_short(v)}" for k, v in top["params"].items())
        presets = fidelities(sweep)
        best = {"name": f"best of sweep #{sweep.id} ({params}) x {seeds} seeds"[:200],
                "variants": list(sweep.variants), "datasets": list(sweep.datasets),
                "seeds": list(range(seeds)), "fidelity": presets if len(presets) > 1 else presets[0],
                "config": {**flatten(sweep.config or {}), **top["params"]}}
    return clean({"sweep_id": sweep.id, "metric": metric, "mode": mode,
                  "algorithm": search.get("algorithm", "random"), "early_stop": search.get("early_stop"),
                  "axes": search_axes(search), "planned_configurations": planned_configurations(search),
                  "active": any(r.status in ACTIVE_STATUSES for r in runs) or (
                      sweep.cancelled_at is None and len(by_config) < planned_configurations(search)),
                  "configurations": configurations, "best": best})


def _short(value: Any) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value)
