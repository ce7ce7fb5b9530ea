"""The plan of a sweep's runs: which runs a submission makes, in which order, and how a run's
config is made and resolved. Submission (`service.sweeps`), an Optuna search's new
configurations (`service.search.runs`) and the dry run's estimate (`service.estimate`) all use
it, so the estimate lays out the runs in the order they are submitted and started.

The order: configuration, then dataset, then preset x variant, then seed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from sqlalchemy.orm import Session

from condt.config import RunConfig, flatten
from condt.data.registry import DatasetFacts, DatasetNotAvailable, dataset_facts
from condt.presets import preset_pretrains, resolve_config
from service.api.schemas.requests import SweepCreate
from service.core.config import get_settings
from service.db import instance_id
from service.models import Run, Sweep, utcnow
from service.search.searchers import expand


@dataclass(frozen=True)
class PlannedRun:
    """One run a sweep will have: its grid point and its config, not yet resolved."""

    config_index: int | None  # the search's configuration (None: the sweep has no search)
    params: dict[str, Any] | None  # that configuration's search-axis values
    dataset: str
    fidelity: str
    variant: str
    seed: int
    config: RunConfig


def fidelities(sweep: SweepCreate | Sweep) -> list[str]:
    """The presets a sweep's grid runs under: a submission's `fidelities()`, a stored sweep's
    column (one preset, or several joined by '+')."""
    if isinstance(sweep, SweepCreate):
        return sweep.fidelities()
    return (sweep.fidelity or "paper").split("+")


def run_config(payload: SweepCreate | Sweep, variant: str, dataset: str, seed: int,
               params: dict[str, Any] | None = None, fidelity: str | None = None) -> RunConfig:
    """One grid point's RunConfig: the sweep's overrides and a search configuration's values,
    plus a checkpoint interval when they leave it unset, so that a run whose worker dies resumes
    from somewhere. `fidelity`: one of the sweep's presets (default: its first)."""
    overrides = {**flatten(payload.config or {}), **(params or {})}
    if "train.checkpoint_every" not in overrides:
        overrides["train.checkpoint_every"] = get_settings().checkpoint_every
    overrides.setdefault("device", "auto")  # the service's default: CUDA where the trial has it
    fidelity = fidelity or fidelities(payload)[0]
    if not preset_pretrains(dataset, variant, fidelity):
        # a grid-wide pre-training length is a budget: it shortens the pre-training of the cells
        # whose recipe has one, and does not give one to a cell trained in parallel (gym's
        # halfcheetah-medium) or to a baseline
        overrides.pop("train.pretrain_steps", None)
    base = RunConfig(variant=variant, dataset=dataset, seed=seed, fidelity=fidelity)
    return base.with_overrides(overrides)


def search_configurations(payload: SweepCreate) -> list[dict[str, Any] | None]:
    """The configurations known at submission: one (no search), every one of a grid or random
    search (Tune's generator), none yet for Optuna (the scheduler asks it as runs finish)."""
    if payload.search is None:
        return [None]
    if payload.search.algorithm == "optuna":
        return []
    return expand(payload.search.model_dump())


def plan_configuration(sweep: SweepCreate | Sweep, index: int | None,
                       params: dict[str, Any] | None) -> list[PlannedRun]:
    """One configuration's runs: every dataset x preset x variant x seed, in that order."""
    return [PlannedRun(index, params, dataset, fidelity, variant, seed,
                       run_config(sweep, variant, dataset, seed, params, fidelity))
            for dataset in sweep.datasets
            for fidelity in fidelities(sweep) for variant in sweep.variants
            for seed in sweep.seeds]


def plan_runs(payload: SweepCreate,
              configurations: list[dict[str, Any] | None] | None = None) -> list[PlannedRun]:
    """Every run the submission of `payload` makes, in the order it makes them (and the
    scheduler starts them). `configurations`: the search's (default: those known at submission,
    `search_configurations`)."""
    if configurations is None:
        configurations = search_configurations(payload)
    searched = payload.search is not None
    return [run for index, params in enumerate(configurations)
            for run in plan_configuration(payload, index if searched else None, params)]


def dataset_facts_or_problem(dataset: str) -> DatasetFacts | str:
    """The dataset's facts, or why it cannot be used (not available here, unreadable)."""
    try:
        return dataset_facts(dataset)
    except DatasetNotAvailable as exc:
        return str(exc)
    except Exception as exc:  # an unreadable store: the run fails with the reason
        return f"dataset '{dataset}' cannot be read: {type(exc).__name__}: {exc}"


def resolve_run(run: Run, config: RunConfig, facts: DatasetFacts | str) -> None:
    """Give `run` its resolved config and exact total, or fail it with the dataset's problem."""
    if isinstance(facts, str):
        run.status, run.error, run.finished_at = "failed", facts, utcnow()
        run.resolved_config, run.total_steps = None, None
        return
    resolved = resolve_config(config, facts)
    run.resolved_config = resolved.model_dump(mode="json")
    run.total_steps = resolved.train.total_steps
    run.dataset_source = facts.source


def add_runs(session: Session, sweep: Sweep, planned: list[PlannedRun],
             facts: dict[str, DatasetFacts | str] | None = None) -> list[Run]:
    """Add the planned runs to `sweep`, resolved, with their checkpoint directories; flushed, not
    committed. `facts`: the datasets' facts already looked up (filled in as they are)."""
    instance = instance_id(session)
    facts = facts if facts is not None else {}
    runs = []
    for p in planned:
        if p.dataset not in facts:
            facts[p.dataset] = dataset_facts_or_problem(p.dataset)
        run = Run(variant=p.variant, dataset=p.dataset, seed=p.seed, status="queued",
                  config=p.config.model_dump(mode="json"), checkpoint_dir="", latest_metrics={},
                  config_index=p.config_index, params=p.params)
        resolve_run(run, p.config, facts[p.dataset])
        sweep.runs.append(run)
        runs.append(run)
    session.flush()
    for run in runs:
        run.checkpoint_dir = str(get_settings().resolved_checkpoint_root() / instance / f"run-{run.id}")
    return runs
