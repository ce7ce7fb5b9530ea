"""What a client sends: `SweepCreate`, the one payload a REST client and the web form send (its
`search` block is `service.search.spec.SearchSpec`).

Its errors are pydantic errors that name the field and what is allowed, so the API's 422 and the
form's inline messages are the same text.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from condt.config import FIDELITIES, VARIANTS, RunConfig, flatten
from condt.data.catalog import DATASETS
from service.core.config import get_settings
from service.resources import Resources
from service.search.searchers import planned_configurations
from service.search.space import axis_samples, no_duplicates
from service.search.spec import SearchSpec

VariantName = Literal[VARIANTS]  # type: ignore[valid-type]
DatasetName = Literal[tuple(DATASETS)]  # type: ignore[valid-type]
FidelityName = Literal[FIDELITIES]  # type: ignore[valid-type]
Seed = Annotated[int, Field(ge=0, le=2**31 - 1)]
GRID_KEYS = ("variant", "dataset", "seed", "fidelity")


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
        return no_duplicates(values)

    @field_validator("fidelity")
    @classmethod
    def _presets(cls, value: str | list[str]) -> str | list[str]:
        if isinstance(value, list):
            if not value:
                raise ValueError("give a preset, 'paper' or 'reference', or a list of both")
            no_duplicates(value)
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
        fixed = flatten(self.config)
        problems = []
        for i, listed in enumerate(self.search.configurations or ()):
            for key in flatten(listed):
                if key.split(".")[0] in GRID_KEYS:
                    problems.append(f"search.configurations[{i}]['{key}']: set {key.split('.')[0]} "
                                    "with the sweep's top-level lists instead")
                elif key in fixed:
                    problems.append(f"search.configurations[{i}]['{key}']: also set in config; "
                                    "remove it from one of them")
            if not problems:
                try:
                    validate_overrides({**fixed, **flatten(listed)})
                except ValueError as exc:
                    problems.append(f"search.configurations[{i}]: {exc}")
        for key, axis in self.search.space.items():
            if key.split(".")[0] in GRID_KEYS:
                problems.append(f"search.space['{key}']: search over {key.split('.')[0]} with the "
                                "sweep's top-level lists instead")
                continue
            if key in fixed:
                problems.append(f"search.space['{key}']: also set in config; remove it from one of them")
                continue
            for value in axis_samples(axis):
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
