"""What /api/runs answers: a run, its details and its metric histories."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, Field

from service.api.schemas.bundles import RunOrigin
from service.api.schemas.common import RunStatus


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
    imported: RunOrigin | None = Field(None, description="a read-only run imported from another "
                                       "instance: its bundle, source ids, commit and machine; None: it "
                                       "ran here")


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
