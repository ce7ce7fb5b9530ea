"""What /api/sweeps answers: a submitted sweep, its rows and details, and a search's ranked
configurations. A dry run's estimate is `service.estimate.SweepEstimate`, defined with the code
that builds it."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, Field

from service.api.schemas.bundles import SweepOrigin
from service.api.schemas.common import RunStatus
from service.api.schemas.runs import RunRow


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
    imported: SweepOrigin | None = Field(None, description="a read-only sweep imported from another "
                                         "instance (its bundle, commits, machines); None: it ran here")


class SweepDetail(SweepRow):
    config: dict[str, Any]
    runs: list[RunRow]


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
