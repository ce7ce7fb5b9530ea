"""The `search` block of a sweep's submission: its space, searcher, metric and early stopping.

Its errors are pydantic errors naming the field and what is allowed, as the rest of the
submission's (`service.api.schemas.requests`)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from condt import mlflow_names as names
from condt.config import flatten
from service.search.space import axis_kind, axis_problem

METRIC_PREFIXES = (names.EVAL_PREFIX, names.LOSS_PREFIX, names.SIMILARITY_PREFIX)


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
        default_factory=dict,
        description="dotted RunConfig key -> one axis: {'grid': [..]}, {'choice': [..]}, "
        "{'uniform': [low, high]}, {'loguniform': [low, high]}, {'randint': [low, high]}, "
        "{'quniform': [low, high, q]}, ... (Ray Tune's names); every algorithm but 'list'")
    algorithm: Literal["random", "grid", "optuna", "list"] = Field(
        "random", description="grid: every grid point; random: grid axes crossed, the others sampled, "
        "num_samples times (Tune's BasicVariantGenerator); optuna: Tune's OptunaSearch (TPE); "
        "list: `configurations` as given (an ablation: one change at a time)")
    configurations: list[dict[str, Any]] | None = Field(
        None, description="algorithm 'list': the configurations, each a set of config overrides "
        "(dotted or nested keys; {} is the sweep's config as it is), ranked like any search's")
    num_samples: int = Field(1, ge=1, le=1000, description="random: repeats of the grid, each freshly "
                             "sampled; optuna: configurations in all; grid: 1")
    metric: str = Field(names.EVAL_NORMALIZED, description="what a run reports and the search ranks: "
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
        problems = [p for key, axis in space.items() if (p := axis_problem(key, axis))]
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
        if self.algorithm == "list":
            return self._fits_list()
        if self.configurations is not None:
            raise ValueError("configurations are for algorithm 'list'; the others search a space")
        if not self.space:
            raise ValueError("give at least one axis, e.g. {\"train.lr\": {\"loguniform\": [1e-5, 1e-3]}}")
        kinds = {key: axis_kind(axis)[0] for key, axis in self.space.items()}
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
            self._fits_optuna(kinds)
        elif self.max_concurrent is not None:
            raise ValueError("max_concurrent is for algorithm 'optuna' (grid and random configurations "
                             "are all queued at once)")
        return self

    def _fits_list(self) -> SearchSpec:
        if self.space:
            raise ValueError("algorithm 'list' runs its configurations as given: give them in "
                             "`configurations`, not `space`")
        if not self.configurations:
            raise ValueError("algorithm 'list' needs configurations, e.g. "
                             "[{}, {\"train.pretrain_lr\": 1e-5}]")
        if self.num_samples != 1 or self.early_stop is not None or self.max_concurrent is not None:
            raise ValueError("algorithm 'list' runs each configuration once, to the end: leave "
                             "num_samples, early_stop and max_concurrent unset")
        seen: dict[str, int] = {}
        for i, config in enumerate(self.configurations):
            if not isinstance(config, dict):
                raise ValueError(f"configurations[{i}] is not an object of config overrides")
            key = repr(sorted(flatten(config).items()))
            if key in seen:
                raise ValueError(f"configurations[{i}] repeats configurations[{seen[key]}]: each "
                                 "configuration once (repeat with seeds instead)")
            seen[key] = i
        return self

    def _fits_optuna(self, kinds: dict[str, str]) -> None:
        grid = [k for k, kind in kinds.items() if kind == "grid"]
        if grid:
            raise ValueError(f"optuna does not search grids ({', '.join(grid)}): use "
                             "{'choice': [...]}, or algorithm 'random'")
        for key, axis in self.space.items():
            values = axis.get("choice") or []
            if any(isinstance(v, (list, dict)) for v in values):
                raise ValueError(f"search.space['{key}']: optuna chooses among numbers, strings "
                                 "and booleans only; use algorithm 'random' for lists")
