"""Pricing: each kind's rates (measured, else provisional: scaled by FLOPs from a measured kind
of its group, `condt.throughput.scaled_rates`), each run's predicted seconds by phase
(`condt.throughput.predict`, plus the trial's own start), and the runs laid out on the
cluster's parallel slots in submission order, as the scheduler starts them."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any

from condt.config import RunConfig
from condt.data.registry import DatasetFacts
from condt.throughput import Rates, predict, scaled_rates
from service.core.config import get_settings
from service.estimate.measuring import Measurer
from service.estimate.models import RunEstimate, RunParts
from service.estimate.rates import from_entry
from service.estimate.runs import Kind, Plan, PricedRun
from worker.ray_backend import Shape, shape_of

# a trial's own start on top of the measured load, in a new runner process (each slot's first
# trial): the process and its imports, and the MLflow run: 10-14 s per run here (a run's wall
# time less its trainer's time and load, on the demo's runs; docs/reproduction.md)
ACTOR_START_S = 12.0
# a trial's whole start in a runner that has run a trial of its shape before (the later trials
# of a sweep, or any trial that finds a runner of an earlier sweep up): the MLflow run, the
# model and the sampler, the dataset already in the runner's memory, so no load is added. The
# records give 0.84 s (idle, the 1M-transition hopper-medium) to 2.66 s (beside another sweep's
# trials) for the later runs of a 10-run sweep (docs/performance.md, a trial's start)
WARM_START_S = 1.5


@dataclass(frozen=True)
class KindRates:
    """Each kind's rates by key (None: not priced yet), the kinds priced provisionally, whether
    some kind is being measured, and what pricing with them has to say."""

    rates: dict[str, Rates | None]
    provisional: set[str]
    measuring: bool
    problems: list[str]

    @property
    def known(self) -> bool:
        """Every kind has a price (measured or provisional)."""
        return bool(self.rates) and all(r is not None for r in self.rates.values())

    @property
    def measured(self) -> int:
        return sum(r is not None for r in self.rates.values()) - len(self.provisional)


def provisional_rates(kind: Kind, entries: dict[str, dict[str, Any]]) -> Rates | None:
    """`kind` priced from the measured kind of its group nearest in FLOPs (`scaled_rates`), or
    None where none of its group is measured yet."""
    same = [e for e in entries.values() if e.get("group") == kind.group and e.get("flops")]
    if not same:
        return None
    main = max(kind.flops["main"], 1.0)
    source = min(same, key=lambda e: abs(math.log(max(e["flops"]["main"], 1.0) / main)))
    try:
        return scaled_rates(Rates.from_json(source), source["flops"], kind.flops)
    except (KeyError, TypeError):
        return None


def kind_rates(plan: Plan, measurer: Measurer, measure: bool = True) -> KindRates:
    """Each of the plan's kinds' rates: stored, else provisional, else None. With `measure`, the
    kinds not stored are measured now (those that failed before are not, and say why)."""
    entries = measurer.book.entries()
    rates = {key: from_entry(entries.get(key)) for key in plan.kinds}
    missing = [plan.kinds[key] for key, r in rates.items() if r is None]
    failed = {k.key: measurer.errors[k.key] for k in missing if k.key in measurer.errors}
    if missing and measure:
        measurer.measure(missing)
    measuring = measurer.pending({k.key for k in missing})
    problems = [f"the step rate of {key.split('|')[0]}/{key.split('|')[1]} could not be measured: "
                f"{error}" for key, error in failed.items()]
    provisional: set[str] = set()
    for kind in missing:
        if kind.key not in failed:
            rates[kind.key] = provisional_rates(kind, entries)
            if rates[kind.key] is not None:
                provisional.add(kind.key)
    for key in plan.kinds:  # what the measurement of a kind found (an environment it could not make)
        for problem in (entries.get(key) or {}).get("problems", []):
            if problem not in problems:
                problems.append(problem)
    return KindRates(rates, provisional, measuring or (bool(missing) and not failed), problems)


def predicted(config: RunConfig, rates: Rates, facts: DatasetFacts,
              warm: bool = False) -> dict[str, float]:
    """A run's predicted seconds by phase and in all ("total"), its trial's start included: in a
    new runner process (the process, then the dataset's load and the trainer's build as
    measured), or with `warm` in one that has run a trial before (`WARM_START_S` in all)."""
    parts = predict(config, rates, facts.num_transitions, facts.mean_episode_length)
    start = WARM_START_S if warm else parts["start"] + ACTOR_START_S
    parts["total"] += start - parts["start"]
    parts["start"] = start
    return parts


def warm_starts(shapes: list[Shape], warm_runners: list[dict[str, Any]] | None, n_slots: int) -> list[bool]:
    """Which runs (their reservations' `shapes`, in submission order) start in a runner that is
    up already: each of the first `n_slots` takes one of its shape while any is left
    (`warm_runners`, as the scheduler publishes them: `RayBackend.warm_runners`), else starts a
    new one; every later run finds its slot's runner warm (the runs of a sweep share a shape)."""
    left = {shape_of(*entry["shape"]): int(entry["count"]) for entry in warm_runners or []}
    warm = []
    for i, shape in enumerate(shapes):
        if i >= n_slots:
            warm.append(True)
        elif left.get(shape, 0) > 0:
            left[shape] -= 1
            warm.append(True)
        else:
            warm.append(False)
    return warm


def price_run(run: PricedRun, rates: Rates, factor: float = 1.0, provisional: bool = False,
              warm: bool = False) -> tuple[float, RunEstimate]:
    """The run's predicted wall time (times the machine's calibration `factor`), and its row of
    the estimate's `per_run`; `warm`: it runs in a runner that has run a trial before."""
    parts = predicted(run.config, rates, run.dataset.facts, warm)
    seconds = parts["total"] * factor
    return seconds, RunEstimate(
        variant=run.config.variant, dataset=run.config.dataset, seed=run.config.seed,
        total_steps=run.config.train.total_steps, seconds=round(seconds, 1), provisional=provisional,
        parts=RunParts(**{k: round(v, 3) for k, v in parts.items() if k != "total"}))


def slots(cluster: dict[str, Any] | None, threads: int) -> tuple[int, list[str]]:
    """Parallel runs the cluster holds, and a problem where that had to be guessed."""
    cpus = ((cluster or {}).get("resources") or {}).get("CPU")
    if cpus:
        return max(int(cpus // max(threads, 1)), 1), []
    settings = get_settings()
    if settings.ray_address is None:  # the embedded Ray: all CPUs unless limited
        cpus = settings.ray_num_cpus or os.cpu_count() or 1
        return max(int(cpus // max(threads, 1)), 1), []
    return 1, ["the Ray cluster's CPUs are not known yet (it is not connected): assumed 1 slot"]


def makespan(durations: list[float], slots: int) -> float:
    """Runs start in order whenever a slot frees up (the scheduler submits in run order)."""
    free = [0.0] * slots
    for d in durations:
        i = min(range(slots), key=free.__getitem__)
        free[i] += d
    return max(free) if durations else 0.0
