"""The runs an estimate prices: the submission's plan (`service.plan`, in its order, an Optuna
search's configurations as random ones), each resolved with its dataset's facts as at
submission, and the kinds of run they fall into (one step rate each: `condt.throughput.rate_key`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from condt.config import RunConfig
from condt.data.catalog import DatasetSpec
from condt.presets import resolve_config
from condt.throughput import rate_group, rate_key, step_flops
from service.api.schemas.requests import SweepCreate
from service.estimate.datasets import Dataset, Datasets
from service.plan import PlannedRun, plan_runs
from service.search.searchers import expand
from service.transitions import needs


@dataclass(frozen=True, eq=False)
class Kind:
    """A kind of run: what its rates are stored under (`key`), the resolved config it is timed
    on, its threads, the group it may be priced provisionally from and its step's FLOPs. One
    object per kind and estimate (compared by identity)."""

    key: str
    config: RunConfig
    threads: int
    group: str
    flops: dict[str, float]
    spec: DatasetSpec

    @classmethod
    def of(cls, config: RunConfig, threads: int, spec: DatasetSpec, key: str | None = None) -> Kind:
        return cls(key or rate_key(config, threads, spec), config, threads,
                   rate_group(config, threads, spec), step_flops(config, spec=spec), spec)


@dataclass(frozen=True)
class PricedRun:
    config: RunConfig  # resolved, as at submission
    dataset: Dataset
    kind: Kind


@dataclass(frozen=True)
class Plan:
    """The priced runs in submission order, their kinds (in the order they first come) and
    what the planning found to say."""

    runs: list[PricedRun]
    kinds: dict[str, Kind]
    problems: list[str] = field(default_factory=list)

    def threads(self, default: int) -> int:
        return max((r.kind.threads for r in self.runs), default=default)


def priced_configurations(payload: SweepCreate) -> tuple[list[dict[str, Any] | None], list[str]]:
    """The configurations a search will run (grid, random: exactly those; Optuna: as many random
    samples of the same space, since it picks as results come in), and what that changes."""
    if payload.search is None:
        return [None], []
    search, problems = payload.search.model_dump(), []
    if search["algorithm"] == "optuna":
        problems.append("Optuna chooses its configurations as results come in: they are priced as "
                        "random samples of the same space")
        search["algorithm"] = "random"
    if search.get("early_stop"):
        problems.append("early stopping ends some runs sooner: the estimate runs every run to the end "
                        "(an upper bound)")
    return expand(search), problems


def priced_plan(payload: SweepCreate) -> tuple[list[PlannedRun], list[str]]:
    """The runs the estimate prices: the submission's plan (`plan_runs`), in its order, with an
    Optuna search's configurations priced as random ones; and what that changes."""
    configurations, problems = priced_configurations(payload)
    return plan_runs(payload, configurations), problems


def resolve_runs(payload: SweepCreate, cpus_per_run: int, datasets: Datasets) -> Plan:
    """The priced plan's runs resolved with their datasets' facts (`datasets`), as at submission;
    a dataset not here is priced as its full-size version, and said so once."""
    planned, problems = priced_plan(payload)
    runs: list[PricedRun] = []
    kinds: dict[str, Kind] = {}
    for run in planned:
        dataset = datasets[run.dataset]
        cfg = resolve_config(run.config, dataset.facts)
        threads = needs(cfg, cpus_per_run)[0]
        key = rate_key(cfg, threads, dataset.spec)
        if key not in kinds:
            kinds[key] = Kind.of(cfg, threads, dataset.spec, key)
        runs.append(PricedRun(cfg, dataset, kinds[key]))
    not_here = dict.fromkeys(r.dataset.problem for r in runs if r.dataset.problem)  # each once
    return Plan(runs, kinds, problems + list(not_here))
