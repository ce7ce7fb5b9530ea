"""The estimate's answer, typed: what `POST /api/sweeps?dry_run=true` returns, and what
`condt sweep submit --dry-run` (`lab.sweep`) and the dashboard's "Estimate cost"
(`dashboard/static/dashboard.js`) read. The one definition of its fields: the estimate builds it
(`service.estimate.answer`), the API returns it as it is and the client parses the JSON with it."""

from __future__ import annotations

from pydantic import BaseModel, Field


class RunParts(BaseModel):
    """A run's predicted seconds by phase (before the calibration factor)."""

    start: float = Field(description="loading the dataset and building the trainer, plus the "
                         "trial's own start (its Ray actor and MLflow run)")
    pretrain: float = Field(description="the contrastive pre-training steps")
    main: float = Field(description="the main-phase steps")
    eval: float = Field(description="the evaluation episodes")
    probes: float = Field(description="the similarity probes and the embedding export")


class RunEstimate(BaseModel):
    variant: str
    dataset: str
    seed: int
    total_steps: int
    seconds: float
    provisional: bool = Field(False, description="priced from a measured kind of its group scaled "
                              "by FLOPs, until its own kind is measured")
    parts: RunParts = Field(description="seconds by phase (before the calibration factor)")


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
