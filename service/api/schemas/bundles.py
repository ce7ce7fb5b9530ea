"""What /api/bundles answers, and the ``imported`` marker every imported sweep and run carries."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, Field


class Origin(BaseModel):
    """Where an imported sweep or run came from."""

    bundle_id: int = Field(description="the bundle here (GET /api/bundles/{id})")
    bundle: str = Field(description="the bundle's name")
    source_instance: str = Field(description="the instance id of the database that exported it")
    source_sweep_id: int = Field(description="its sweep's id there")
    exported_at: str
    imported_at: str


class SweepOrigin(Origin):
    commits: list[str] = Field(description="the commits its runs ran at (their MLflow git_sha tags)")
    machines: list[str] = Field(description="where its runs trained: host, CPU, device")


class RunOrigin(Origin):
    source_run_id: int = Field(description="the run's id there")
    source_mlflow_run_id: str | None = Field(description="its MLflow run in the source's store")
    commit: str | None = Field(description="the commit it ran at (its MLflow git_sha tag)")
    machine: dict[str, Any] = Field(description="host, cpu, cpu_isa, device it trained on")
    machine_text: str
    dataset_digest: str | None = Field(description="its training data's digest (condt.mlflow_dataset)")
    budget: str | None = Field(description="fidelity/steps/pretrain steps/eval episodes")


class BundleSweepRow(BaseModel):
    id: int = Field(description="the sweep's id here (read-only)")
    name: str
    source_id: int = Field(description="its id in the exporting instance")
    runs: int


class BundleRow(BaseModel):
    id: int
    name: str
    sha256: str = Field(description="of the bundle's payload")
    format_version: int
    source_instance: str
    exported_at: str
    imported_at: str
    bytes: int
    exporter: dict[str, Any] | None = Field(description="host, commit and version of the exporter")
    commits: list[str] = Field(description="the commits the runs ran at")
    machines: list[str]
    budgets: list[str]
    runs: int
    sweeps: list[BundleSweepRow]
