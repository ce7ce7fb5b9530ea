"""What /api/sweeps answers: a submitted sweep, its estimate (dry run), its rows and details, and a
search's ranked configurations."""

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


class RunEstimate(BaseModel):
    variant: str
    dataset: str
    seed: int
    total_steps: int
    seconds: float
    provisional: bool = Field(False, description="priced from a measured kind of its group scaled "
                              "by FLOPs, until its own kind is measured")
    parts: dict[str, float] = Field(description="seconds by phase: start, pretrain, main, eval, probes "
                                    "(before the calibration factor)")


class Calibration(BaseModel):
    factor: float = Field(description="the median of recent finished runs' wall seconds over their "
                          "predicted seconds; every run's seconds are multiplied by it")
    runs: int = Field(description="finished runs it is the median of (0: none yet, factor 1)")


class SweepEstimate(BaseModel):
    """The answer of a dry run: what the sweep would cost here, nothing stored."""

    runs: int
    runnable: int = Field(description="runs whose dataset is on this machine")
    total_steps: int = Field(description="gradient steps of all runs, pre-training included")
    eval_episodes: int
    slots: int = Field(description="runs the cluster trains at once")
    measuring: bool = Field(description="this machine's step rates for some kind of run are being "
                            "measured (once per kind and machine): ask again for the final price")
    kinds: int = Field(0, description="kinds of run the sweep has (one step rate each: model "
                       "shape, batch sizes, variant, domain, precision, threads)")
    kinds_measured: int = Field(0, description="of those, the kinds whose rates are measured "
                                "(while `measuring`, how far the measurement is)")
    kinds_provisional: int = Field(0, description="kinds not measured yet, priced from a measured "
                                   "kind of the same domain, device, precision and threads by FLOPs")
    provisional: bool = Field(False, description="some runs are priced provisionally")
    measure_seconds_left: float | None = Field(None, description="while `measuring`: the expected "
                                               "seconds until every kind is measured")
    measuring_any: bool = Field(False, description="a measurement of any kind (this sweep's or "
                                "another dry run's) is running on this machine now: trials started "
                                "meanwhile share the cores with it and run slower than priced")
    wall_seconds: float | None = Field(description="the sweep alone on this cluster (null until "
                                       "one kind of each group is measured)")
    cpu_hours: float | None
    calibration: Calibration = Field(default_factory=lambda: Calibration(factor=1.0, runs=0))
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
