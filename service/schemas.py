"""Request and response shapes of the API (the OpenAPI at /docs is generated from these).

`SweepCreate` is the one payload a REST client and the web form send. Its errors are pydantic
errors that name the field and what is allowed, so the API's 422 and the form's inline messages
are the same text.
"""

from __future__ import annotations

from collections import Counter
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from condt.config import FIDELITIES, VARIANTS, RunConfig
from condt.data.catalog import DATASETS
from service.core.config import get_settings
from service.models import RUN_STATUSES

VariantName = Literal[VARIANTS]  # type: ignore[valid-type]
DatasetName = Literal[tuple(DATASETS)]  # type: ignore[valid-type]
FidelityName = Literal[FIDELITIES]  # type: ignore[valid-type]
RunStatus = Literal[RUN_STATUSES]  # type: ignore[valid-type]
Seed = Annotated[int, Field(ge=0, le=2**31 - 1)]
GRID_KEYS = ("variant", "dataset", "seed", "fidelity")


def _no_duplicates(values: list[Any]) -> list[Any]:
    dups = sorted({str(v) for v, n in Counter(values).items() if n > 1})
    if dups:
        raise ValueError(f"duplicates are not allowed; repeated: {', '.join(dups)}")
    return values


def _count(items: list[Any], noun: str) -> str:
    return f"{len(items)} {noun}{'' if len(items) == 1 else 's'}"


def validate_overrides(config: dict[str, Any]) -> RunConfig:
    """The overrides applied to a default `RunConfig`; ValueError naming the bad key or value."""
    grid = [k for k in config if k.split(".")[0] in GRID_KEYS]
    if grid:
        raise ValueError(f"config may not set {', '.join(sorted(grid))}: use the sweep's top-level "
                         "'variants', 'datasets', 'seeds' and 'fidelity'")
    try:
        return RunConfig().with_overrides(config)
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(str(p) for p in e['loc']) or 'config'}: {e['msg']}"
                             for e in exc.errors())
        raise ValueError(f"invalid config: {problems}") from None
    except (ValueError, TypeError, KeyError, AttributeError) as exc:
        raise ValueError(str(exc) if isinstance(exc, ValueError) else f"invalid config: {exc}") from None


class SweepCreate(BaseModel):
    """A grid: every variant x dataset x seed is one run with the same config overrides."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{
        "name": "hopper smoke test", "variants": ["dt", "condt"], "datasets": ["hopper-medium"],
        "seeds": [0, 1], "fidelity": "paper",
        "config": {"train": {"steps": 60, "pretrain_steps": 20, "log_every": 10},
                   "eval": {"episodes": 2, "every": 30, "max_steps": 100},
                   "model": {"embed_dim": 32, "n_layer": 1}}}]})

    name: str | None = Field(None, max_length=200, description="a label; default: derived from the grid")
    # emptiness is checked in `_unique` so the message can name the choices; minItems stays in
    # the OpenAPI schema
    variants: list[VariantName] = Field(description=f"any of: {', '.join(VARIANTS)}",
                                        json_schema_extra={"minItems": 1})
    datasets: list[DatasetName] = Field(description="registry names, e.g. hopper-medium",
                                        json_schema_extra={"minItems": 1})
    seeds: list[Seed] = Field(description="training seeds (non-negative integers)",
                              json_schema_extra={"minItems": 1})
    config: dict[str, Any] = Field(
        default_factory=dict, description="RunConfig overrides, nested ({'train': {'steps': 100}}) "
        "or dotted ({'train.steps': 100}); unknown keys are rejected")
    fidelity: FidelityName = Field("paper", description="preset family: paper or reference")

    @field_validator("variants", "datasets", "seeds")
    @classmethod
    def _unique(cls, values: list[Any], info) -> list[Any]:
        if not values:
            choices = {"variants": f"choose at least one of: {', '.join(VARIANTS)}",
                       "datasets": "choose at least one dataset, e.g. hopper-medium "
                                   "(GET /api/datasets lists them)",
                       "seeds": "give at least one training seed, e.g. [0, 1, 2]"}
            raise ValueError(choices[info.field_name])
        return _no_duplicates(values)

    @field_validator("config")
    @classmethod
    def _valid_overrides(cls, value: dict[str, Any]) -> dict[str, Any]:
        validate_overrides(value)
        return value

    @model_validator(mode="after")
    def _grid_within_limit(self) -> SweepCreate:
        limit = get_settings().max_grid_size
        size = len(self.variants) * len(self.datasets) * len(self.seeds)
        if size > limit:
            raise ValueError(
                f"the grid has {size} runs ({_count(self.variants, 'variant')} x "
                f"{_count(self.datasets, 'dataset')} x {_count(self.seeds, 'seed')}); "
                f"at most {limit} are allowed "
                "(CONDT_MAX_GRID_SIZE): split it into several sweeps")
        return self


class RunBrief(BaseModel):
    id: int
    variant: str
    dataset: str
    seed: int
    status: RunStatus


class SweepCreated(BaseModel):
    id: int
    name: str
    runs: list[RunBrief]


class RunEstimate(BaseModel):
    variant: str
    dataset: str
    seed: int
    total_steps: int
    seconds: float
    parts: dict[str, float] = Field(description="seconds by phase: start, pretrain, main, eval, probes")


class SweepEstimate(BaseModel):
    """The answer of a dry run: what the sweep would cost here, nothing stored."""

    runs: int
    runnable: int = Field(description="runs whose dataset is on this machine")
    total_steps: int = Field(description="gradient steps of all runs, pre-training included")
    eval_episodes: int
    slots: int = Field(description="runs the cluster trains at once")
    measuring: bool = Field(description="this machine's step rates for some kind of run are being "
                            "measured (once, under a minute): ask again for the wall time")
    wall_seconds: float | None = Field(description="the sweep alone on an idle cluster")
    cpu_hours: float | None
    queued_ahead: int = Field(description="runs of other sweeps queued or running now")
    machine: str
    per_run: list[RunEstimate]
    problems: list[str]


class StatusCounts(BaseModel):
    queued: int = 0
    running: int = 0
    succeeded: int = 0
    failed: int = 0
    cancelled: int = 0


class SweepRow(BaseModel):
    id: int
    name: str
    created_at: str
    status: RunStatus
    fidelity: str
    variants: list[str]
    datasets: list[str]
    seeds: list[int]
    counts: StatusCounts
    progress: float
    n_runs: int


class RunRow(BaseModel):
    id: int
    sweep_id: int
    variant: str
    dataset: str
    seed: int
    status: RunStatus
    step: int
    total_steps: int | None
    progress: float
    latest_metrics: dict[str, float | None]
    mlflow_run_id: str | None
    error: str | None
    attempts: int
    dataset_source: str | None
    created_at: str
    started_at: str | None
    finished_at: str | None


class SweepDetail(SweepRow):
    config: dict[str, Any]
    runs: list[RunRow]


class RunDetail(RunRow):
    config: dict[str, Any] = Field(description="the RunConfig, resolved at submission (the config as "
                                   "submitted only where its dataset was missing then)")
    config_resolved: bool
    mlflow_url: str | None
    failures: int
    resumed_from_step: int | None
    worker: dict[str, Any] | None
    error_detail: str | None
    checkpoint_files: list[str]


class MetricPoint(BaseModel):
    step: int
    value: float | None


class BudgetChoice(BaseModel):
    key: str = Field(description="fidelity/main steps/eval episodes, or 'unknown'")
    runs: int
    label: str


class ResultsTable(BaseModel):
    table: str
    title: str
    view: str
    score: str
    budget: str = Field(description="'auto' (each cell: its largest budget with 2+ seeds) or a key")
    budgets: list[BudgetChoice] = Field(description="the main budgets the table's runs have")
    rows: list[dict[str, Any]] = Field(description="one per cell, each with its `budget`")
    verdicts: list[dict[str, Any]]
    sources: dict[str, list[str]]


class Problem(BaseModel):
    detail: str
