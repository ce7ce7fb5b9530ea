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
from service.resources import Resources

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


METRIC_PREFIXES = ("eval/", "loss/", "similarity/")


def _axis_problem(key: str, axis: Any) -> str | None:
    """What is wrong with one search axis, if anything (checked without importing Tune)."""
    from service.search import AXIS_KINDS

    kinds = ", ".join(AXIS_KINDS)
    if not isinstance(axis, dict) or len(axis) != 1:
        return f"search.space['{key}'] must be one of {{kind: values}} with kind one of: {kinds}"
    ((kind, args),) = axis.items()
    if kind not in AXIS_KINDS:
        return f"search.space['{key}']: unknown kind '{kind}'; use one of: {kinds}"
    if not isinstance(args, list) or not args:
        return f"search.space['{key}']: {kind} takes a non-empty list, e.g. {{\"{kind}\": [...]}}"
    if kind in ("grid", "choice"):
        return _no_duplicate_problem(key, args)
    bounds = {"uniform": 2, "loguniform": 2, "randint": 2, "lograndint": 2, "quniform": 3,
              "qloguniform": 3, "qrandint": 3, "qlograndint": 3, "randn": 2, "qrandn": 3}[kind]
    if len(args) != bounds or not all(isinstance(a, (int, float)) and not isinstance(a, bool) for a in args):
        shape = "[mean, sd]" if kind.endswith("randn") else "[low, high]"
        return f"search.space['{key}']: {kind} takes {shape}{', q' if bounds == 3 else ''} as numbers"
    if kind.endswith("randn"):
        return None if args[1] > 0 else f"search.space['{key}']: {kind}'s sd must be > 0"
    low, high = args[0], args[1]
    if not low < high:
        return f"search.space['{key}']: {kind} needs low < high, got {low} and {high}"
    if "log" in kind and low <= 0:
        return f"search.space['{key}']: {kind} needs low > 0, got {low}"
    if kind.endswith("randint") and not all(float(a).is_integer() for a in args[:2]):
        return f"search.space['{key}']: {kind} takes integer bounds"
    if bounds == 3 and not args[2] > 0:
        return f"search.space['{key}']: {kind}'s q must be > 0"
    return None


def _no_duplicate_problem(key: str, values: list[Any]) -> str | None:
    import json

    try:
        _no_duplicates([json.dumps(v, sort_keys=True) for v in values])
    except ValueError as exc:
        return f"search.space['{key}']: {exc}"
    except TypeError:
        return f"search.space['{key}']: values must be JSON numbers, strings, booleans or lists"
    return None


def _axis_samples(axis: dict[str, list[Any]]) -> list[Any]:
    """Values to validate an axis with against RunConfig: every listed value, or its bounds."""
    ((kind, args),) = axis.items()
    if kind in ("grid", "choice"):
        return list(args)
    if kind.endswith("randn"):
        return [args[0]]
    low, high = args[0], args[1]
    return [int(low), int(high) - (0 if kind.startswith("q") else 1)] \
        if kind.endswith("randint") else [low, high]


class AshaOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")

    grace_period: int | None = Field(None, ge=1, description="main steps before a run can be stopped; "
                                     "default: its first evaluation (eval/ metrics) or log step")
    reduction_factor: float = Field(2.0, gt=1, description="ASHA's eta: rungs at grace x eta^k; "
                                    "the best 1/eta of the runs at a rung go on")


class SearchSpec(BaseModel):
    """A hyperparameter search: Ray Tune's search space, searcher and early stopping
    (`service.search`). Each configuration runs for every variant x dataset x seed."""

    model_config = ConfigDict(extra="forbid")

    space: dict[str, dict[str, Any]] = Field(
        description="dotted RunConfig key -> one axis: {'grid': [..]}, {'choice': [..]}, "
        "{'uniform': [low, high]}, {'loguniform': [low, high]}, {'randint': [low, high]}, "
        "{'quniform': [low, high, q]}, ... (Ray Tune's names)", json_schema_extra={"minProperties": 1})
    algorithm: Literal["random", "grid", "optuna"] = Field(
        "random", description="grid: every grid point; random: grid axes crossed, the others sampled, "
        "num_samples times (Tune's BasicVariantGenerator); optuna: Tune's OptunaSearch (TPE)")
    num_samples: int = Field(1, ge=1, le=1000, description="random: repeats of the grid, each freshly "
                             "sampled; optuna: configurations in all; grid: 1")
    metric: str = Field("eval/normalized_mean", description="what a run reports and the search ranks: "
                        "an eval/, loss/ or similarity/ metric; a run's result is its latest value")
    mode: Literal["max", "min"] = "max"
    early_stop: Literal["asha"] | None = Field(None, description="'asha': Tune's ASHA stops runs "
                                               "that trail at a rung (status 'stopped')")
    asha: AshaOptions = Field(default_factory=AshaOptions)
    max_concurrent: int | None = Field(None, ge=1, description="optuna: configurations in flight at "
                                       "once (default 2); others: all at once, Ray's CPUs bound it")
    seed: int = Field(0, ge=0, description="the searcher's random seed (same seed, same configurations)")

    @field_validator("space")
    @classmethod
    def _valid_axes(cls, space: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
        if not space:
            raise ValueError("give at least one axis, e.g. {\"train.lr\": {\"loguniform\": [1e-5, 1e-3]}}")
        problems = [p for key, axis in space.items() if (p := _axis_problem(key, axis))]
        if problems:
            raise ValueError("; ".join(problems))
        return space

    @field_validator("metric")
    @classmethod
    def _known_metric(cls, metric: str) -> str:
        if not metric.startswith(METRIC_PREFIXES) or metric in METRIC_PREFIXES:
            raise ValueError(f"'{metric}' is not a metric runs report: use one that starts with "
                             f"{', '.join(METRIC_PREFIXES)} (e.g. eval/normalized_mean, loss/dt)")
        return metric

    @model_validator(mode="after")
    def _fits_algorithm(self) -> SearchSpec:
        kinds = {key: next(iter(axis)) for key, axis in self.space.items()}
        if self.algorithm == "grid":
            sampled = [k for k, kind in kinds.items() if kind != "grid"]
            if sampled:
                raise ValueError(f"algorithm 'grid' takes grid axes only; {', '.join(sampled)} "
                                 "are sampled: use algorithm 'random'")
            if self.num_samples != 1:
                raise ValueError("algorithm 'grid' runs each grid point once (num_samples 1); "
                                 "repeat with seeds instead")
        keys = sorted(self.space)
        nested = [(a, b) for a, b in zip(keys, keys[1:], strict=False) if b.startswith(a + ".")]
        if nested:
            a, b = nested[0]
            raise ValueError(f"search.space has both '{a}' and '{b}', which is inside it: keep one")
        if self.algorithm == "optuna":
            grid = [k for k, kind in kinds.items() if kind == "grid"]
            if grid:
                raise ValueError(f"optuna does not search grids ({', '.join(grid)}): use "
                                 "{'choice': [...]}, or algorithm 'random'")
            for key, axis in self.space.items():
                values = axis.get("choice") or []
                if any(isinstance(v, (list, dict)) for v in values):
                    raise ValueError(f"search.space['{key}']: optuna chooses among numbers, strings "
                                     "and booleans only; use algorithm 'random' for lists")
        elif self.max_concurrent is not None:
            raise ValueError("max_concurrent is for algorithm 'optuna' (grid and random configurations "
                             "are all queued at once)")
        return self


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
    fidelity: FidelityName | list[FidelityName] = Field(
        "paper", description="preset family: paper or reference, or both as a list "
        "(['paper', 'reference']: every run under each preset, the paper's recipe beside the code's)")
    search: SearchSpec | None = Field(None, description="a hyperparameter search over config keys "
                                      "(Ray Tune); every configuration runs the whole grid")
    resources: Resources | None = Field(None, description="what each trial reserves on Ray: "
                                        "gpus_per_trial (a fraction shares a GPU), cpus_per_trial, memory_gb")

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

    @field_validator("fidelity")
    @classmethod
    def _presets(cls, value: str | list[str]) -> str | list[str]:
        if isinstance(value, list):
            if not value:
                raise ValueError("give a preset, 'paper' or 'reference', or a list of both")
            _no_duplicates(value)
            return value[0] if len(value) == 1 else value
        return value

    def fidelities(self) -> list[str]:
        """The presets every grid point runs under, in order."""
        return list(self.fidelity) if isinstance(self.fidelity, list) else [self.fidelity]

    @field_validator("config")
    @classmethod
    def _valid_overrides(cls, value: dict[str, Any]) -> dict[str, Any]:
        validate_overrides(value)
        return value

    @model_validator(mode="after")
    def _resources_fit_config(self) -> SweepCreate:
        problem = self.resources.device_problem(self.config) if self.resources is not None else None
        if problem:
            raise ValueError(problem)
        return self

    @model_validator(mode="after")
    def _search_fits_config(self) -> SweepCreate:
        if self.search is None:
            return self
        from condt.config import flatten

        fixed = flatten(self.config)
        problems = []
        for key, axis in self.search.space.items():
            if key.split(".")[0] in GRID_KEYS:
                problems.append(f"search.space['{key}']: search over {key.split('.')[0]} with the "
                                "sweep's top-level lists instead")
                continue
            if key in fixed:
                problems.append(f"search.space['{key}']: also set in config; remove it from one of them")
                continue
            for value in _axis_samples(axis):
                try:
                    validate_overrides({**self.config, key: value})
                except ValueError as exc:
                    problems.append(f"search.space['{key}'] = {value!r}: {exc}")
                    break
        if problems:
            raise ValueError("; ".join(problems))
        return self

    def configurations(self) -> int:
        """Configurations the sweep runs (1 without a search)."""
        if self.search is None:
            return 1
        from service.search import planned_configurations

        return planned_configurations(self.search.model_dump())

    @model_validator(mode="after")
    def _grid_within_limit(self) -> SweepCreate:
        limit = get_settings().max_grid_size
        configs = self.configurations()
        presets = len(self.fidelities())
        size = len(self.variants) * len(self.datasets) * len(self.seeds) * configs * presets
        if size > limit:
            searched = f" x {configs} configurations" if self.search is not None else ""
            both = f" x {presets} presets" if presets > 1 else ""
            raise ValueError(
                f"the grid has {size} runs ({_count(self.variants, 'variant')} x "
                f"{_count(self.datasets, 'dataset')} x {_count(self.seeds, 'seed')}{searched}{both}); "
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
    stopped: int = 0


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
    search: dict[str, Any] | None = Field(None, description="the search block as submitted")
    planned_runs: int = Field(description="runs in all once every configuration is made (an Optuna "
                              "search adds configurations as earlier ones finish)")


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
    config_index: int | None = Field(None, description="a search's configuration (0, 1, ...)")
    params: dict[str, Any] | None = Field(None, description="the configuration's search-axis values")
    stop_reason: str | None = Field(None, description="why early stopping ended the run")
    stop_step: int | None = Field(None, description="the main step early stopping judged it at")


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


class CellResult(BaseModel):
    variant: str
    dataset: str
    mean: float | None = Field(description="mean over the seeds that finished")
    se: float | None = Field(description="standard error of that mean (2+ seeds)")
    n: int = Field(description="finished runs (early-stopped and failed ones are not counted)")
    values: list[float]
    stopped: int
    stopped_values: list[float] = Field(description="the values early-stopped runs had when stopped")
    stopped_at: list[int] = Field(description="main steps early-stopped runs were stopped at")
    failed: int
    active: int
    run_ids: list[int]


class ConfigurationResult(BaseModel):
    index: int
    params: dict[str, Any]
    cells: list[CellResult]
    mean: float | None = Field(description="mean over every finished run of the configuration")
    se: float | None
    n: int
    value: float | None = Field(description="what it is ordered and plotted by: the mean, else the "
                                "mean of its early-stopped runs' values at the stop")
    rank: int | None = Field(description="1 = best by mean (mode-aware), among the configurations "
                             "whose runs all finished; None while none has, or if any was stopped early")


class SearchResults(BaseModel):
    sweep_id: int
    metric: str
    mode: str
    algorithm: str
    early_stop: str | None
    axes: list[str]
    planned_configurations: int
    active: bool = Field(description="runs are queued or running, or configurations are still to come")
    configurations: list[ConfigurationResult] = Field(description="ranked: best first")
    best: dict[str, Any] | None = Field(description="a POST /api/sweeps body that runs the best "
                                        "configuration, fixed, with more seeds (`seeds` query)")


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
    preset: str = Field("auto", description="whose runs the cells show: auto, paper or reference")
    rows: list[dict[str, Any]] = Field(description="one per cell, each with its `budget`, its "
                                       "`fidelity` and its `state_information` (the probe)")
    verdicts: list[dict[str, Any]]
    preset_comparisons: list[dict[str, Any]] = Field(
        default_factory=list, description="cells with runs of both presets at one budget: each "
        "preset's mean, SE and n, their difference (paper - reference) and a Welch verdict")
    sources: dict[str, list[str]]


class Problem(BaseModel):
    detail: str
