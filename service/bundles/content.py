"""What a bundle's payload holds at format version 1, as pydantic models: `Payload.read` checks a
payload whole (every field, every run's config as this version's `RunConfig`) before anything is
stored, and says which sweep, run and field it could not read.

Any change to these shapes is a new format version (`service.bundles.format.VERSION`); a reader
refuses fields it does not know rather than drop them.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from condt.config import RunConfig
from service.bundles.format import BundleError
from service.models import TERMINAL_STATUSES

Status = Literal[tuple(sorted(TERMINAL_STATUSES))]  # type: ignore[valid-type]
Point = tuple[int, float | None, int]  # step, value (None: not finite), timestamp (ms)


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class DatasetInput(_Strict):
    """A run's MLflow dataset input (metadata only: `condt.mlflow_dataset`)."""

    name: str
    digest: str
    source_type: str | None = None
    source: str | None = None
    schema_: str | None = Field(None, alias="schema")
    profile: str | None = None
    context: str | None = None

    model_config = ConfigDict(extra="forbid", populate_by_name=True)


class MlflowRecord(_Strict):
    """The run's MLflow run in the source store: every metric's history, tags, params, inputs."""

    run_id: str
    status: str
    start_time: int | None = None
    end_time: int | None = None
    tags: dict[str, str] = {}
    params: dict[str, str] = {}
    metrics: dict[str, list[Point]] = {}
    datasets: list[DatasetInput] = []


class Machine(_Strict):
    """Where the run trained, from its own record: the worker's host, the CPU and the device."""

    host: str | None = None
    cpu: str | None = None
    cpu_isa: str | None = None
    device: str | None = None


class ExportedRun(_Strict):
    source_id: int
    variant: str
    dataset: str
    seed: int
    status: Status
    config: dict[str, Any]
    resolved_config: dict[str, Any] | None
    step: int
    total_steps: int | None
    latest_metrics: dict[str, float | None]
    error: str | None
    error_detail: str | None
    attempts: int
    failures: int
    resumed_from_step: int | None
    config_index: int | None
    params: dict[str, Any] | None
    stop_reason: str | None
    stop_step: int | None
    worker: dict[str, Any] | None
    dataset_source: str | None
    eval_history: list[Any] | None
    normalized_history: list[Any] | None
    total_seconds: float | None
    embeddings: dict[str, Any] | None
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    commit: str | None = Field(description="the git_sha tag of the run's MLflow run")
    machine: Machine
    budget: str | None = Field(description="`condt.records.Budget.key()` of its resolved config")
    mlflow: MlflowRecord | None = Field(description="None: the run never reached MLflow")


class ExportedSweep(_Strict):
    source_id: int
    name: str
    created_at: datetime
    cancelled_at: datetime | None
    fidelity: str
    variants: list[str]
    datasets: list[str]
    seeds: list[Any]
    config: dict[str, Any]
    search: dict[str, Any] | None
    resources: dict[str, Any] | None
    status: Literal["succeeded", "failed", "cancelled"]
    payload: dict[str, Any] = Field(description="the body of POST /api/sweeps that submits it again")
    runs: list[ExportedRun]


class Source(_Strict):
    instance: str = Field(description="the exporting database's instance id (`service.db.instance_id`)")
    host: str
    exporter_commit: str = Field(description="the commit of the ConDT Lab that exported (not the runs')")
    condt_version: str


class Payload(_Strict):
    name: str = Field(min_length=1, max_length=200)
    exported_at: datetime
    source: Source
    sweeps: list[ExportedSweep] = Field(min_length=1)

    @classmethod
    def read(cls, data: dict[str, Any]) -> Payload:
        """The payload checked whole; a `BundleError` (422) naming the first faults otherwise."""
        try:
            payload = cls.model_validate(data)
        except ValidationError as exc:
            raise BundleError("the bundle's content does not fit format version 1: "
                              + _problems(exc, data), 422) from None
        for sweep in payload.sweeps:
            for run in sweep.runs:
                for config in (run.config, run.resolved_config):
                    try:
                        if config is not None:
                            RunConfig.model_validate(config)
                    except ValidationError as exc:
                        raise BundleError(f"run {run.source_id} of sweep {sweep.source_id} has a config this "
                                          f"version cannot read: {_problems(exc)}", 422) from None
        return payload


def _problems(exc: ValidationError, data: Any = None, most: int = 3) -> str:
    """The first `most` errors as 'where: what', a sweep or run named by its source id."""
    out = []
    for error in exc.errors()[:most]:
        out.append(f"{_where(error['loc'], data)}: {error['msg']}")
    more = len(exc.errors()) - most
    return "; ".join(out) + (f" (and {more} more)" if more > 0 else "")


def _where(loc: tuple, data: Any) -> str:
    parts, node = [], data
    for i, key in enumerate(loc):
        node = node[key] if isinstance(node, (dict, list)) and _has(node, key) else None
        if isinstance(key, int) and i > 0 and loc[i - 1] in ("sweeps", "runs"):
            source = node.get("source_id") if isinstance(node, dict) else None
            kind = "sweep" if loc[i - 1] == "sweeps" else "run"
            parts[-1] = f"{kind} {source if source is not None else key}"
            continue
        parts.append(str(key))
    return ".".join(parts) or "payload"


def _has(node: dict | list, key: Any) -> bool:
    return key in node if isinstance(node, dict) else isinstance(key, int) and 0 <= key < len(node)
