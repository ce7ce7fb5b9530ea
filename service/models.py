"""The service's tables (SQLAlchemy 2): sweeps, their runs, and a key-value meta table.

Every change to them comes with a migration in service/migrations/versions (`service.db.upgrade`).

The database is the desired state: the scheduler makes Ray match it. A run row holds everything
needed to resume it on any controller — its config, checkpoint directory and MLflow run id — and
what the dashboard shows (progress, latest metrics) plus, once finished, the numbers the paper
tables aggregate (eval histories, run time), so results pages never wait on MLflow.
"""

from __future__ import annotations

from datetime import datetime, timezone
from typing import Any

from sqlalchemy import JSON, DateTime, Float, ForeignKey, Integer, LargeBinary, String, Text
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

from condt.config import RunConfig

# `stopped`: ended early by a search's early-stopping rule (ASHA); never a failure
RUN_STATUSES: tuple[str, ...] = ("queued", "running", "succeeded", "failed", "cancelled", "stopped")
ACTIVE_STATUSES: frozenset[str] = frozenset({"queued", "running"})
TERMINAL_STATUSES: frozenset[str] = frozenset({"succeeded", "failed", "cancelled", "stopped"})


def utcnow() -> datetime:
    return datetime.now(timezone.utc).replace(tzinfo=None)  # stored naive, always UTC


def run_progress(status: str, step: int, total_steps: int | None) -> float:
    """0..1: a succeeded run is done; otherwise its step over its total."""
    if status == "succeeded":
        return 1.0
    if status == "stopped":  # done: it ran as far as it was meant to
        return 1.0
    if not total_steps:
        return 0.0
    return max(0.0, min(1.0, step / total_steps))


class Base(DeclarativeBase):
    type_annotation_map = {dict[str, Any]: JSON, list[Any]: JSON}


class Meta(Base):
    __tablename__ = "meta"

    key: Mapped[str] = mapped_column(String(64), primary_key=True)
    value: Mapped[str] = mapped_column(Text)


class Sweep(Base):
    __tablename__ = "sweeps"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(200))
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)
    fidelity: Mapped[str] = mapped_column(String(16))
    variants: Mapped[list[Any]] = mapped_column(JSON)
    datasets: Mapped[list[Any]] = mapped_column(JSON)
    seeds: Mapped[list[Any]] = mapped_column(JSON)
    config: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)  # the overrides as submitted
    cancelled_at: Mapped[datetime | None] = mapped_column(DateTime, nullable=True)
    # a hyperparameter search (`service.search`): its spec as submitted, and the pickled state of
    # its Tune objects (the Optuna searcher, the ASHA schedulers), saved in the same transaction
    # as the runs they decided about, so a controller restart resumes them
    search: Mapped[dict[str, Any] | None] = mapped_column(JSON(none_as_null=True), nullable=True)
    searcher_state: Mapped[bytes | None] = mapped_column(LargeBinary, nullable=True, deferred=True)
    stopper_state: Mapped[bytes | None] = mapped_column(LargeBinary, nullable=True, deferred=True)
    # what each trial reserves on Ray (`service.resources.Resources`), as submitted; None: defaults
    resources: Mapped[dict[str, Any] | None] = mapped_column(JSON(none_as_null=True), nullable=True)

    runs: Mapped[list[Run]] = relationship(back_populates="sweep", order_by="Run.id",
                                           cascade="all, delete-orphan")


class Run(Base):
    __tablename__ = "runs"

    id: Mapped[int] = mapped_column(primary_key=True)
    sweep_id: Mapped[int] = mapped_column(ForeignKey("sweeps.id"), index=True)
    variant: Mapped[str] = mapped_column(String(32))
    dataset: Mapped[str] = mapped_column(String(64))
    seed: Mapped[int] = mapped_column(Integer)
    status: Mapped[str] = mapped_column(String(16), default="queued", index=True)
    # the large columns load only when read (a sweep's status page never reads them)
    config: Mapped[dict[str, Any]] = mapped_column(JSON, deferred=True)  # as submitted, presets unresolved
    # resolved at submission (None only while its dataset is not available)
    resolved_config: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True, deferred=True)

    step: Mapped[int] = mapped_column(Integer, default=0)
    total_steps: Mapped[int | None] = mapped_column(Integer, nullable=True)
    latest_metrics: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    error_detail: Mapped[str | None] = mapped_column(Text, nullable=True, deferred=True)  # a traceback

    # resumability: written before the work starts, reused by every attempt
    checkpoint_dir: Mapped[str] = mapped_column(Text)
    mlflow_run_id: Mapped[str | None] = mapped_column(String(64), nullable=True)
    actor_name: Mapped[str | None] = mapped_column(String(128), nullable=True)  # the live attempt
    attempts: Mapped[int] = mapped_column(Integer, default=0)  # submissions to Ray
    failures: Mapped[int] = mapped_column(Integer, default=0)  # worker deaths (counted for retries)
    resumed_from_step: Mapped[int | None] = mapped_column(Integer, nullable=True)
    # a search's runs: which configuration (0, 1, ... in the order the searcher made them) and
    # its values of the search axes (dotted keys); why and where early stopping ended it
    config_index: Mapped[int | None] = mapped_column(Integer, nullable=True, index=True)
    params: Mapped[dict[str, Any] | None] = mapped_column(JSON(none_as_null=True), nullable=True)
    stop_reason: Mapped[str | None] = mapped_column(Text, nullable=True)
    stop_step: Mapped[int | None] = mapped_column(Integer, nullable=True)  # main step of the decision
    worker: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)  # pid, node

    # results, reported by the trial when it succeeds
    dataset_source: Mapped[str | None] = mapped_column(String(256), nullable=True)
    eval_history: Mapped[list[Any] | None] = mapped_column(JSON, nullable=True, deferred=True)
    normalized_history: Mapped[list[Any] | None] = mapped_column(JSON, nullable=True, deferred=True)
    total_seconds: Mapped[float | None] = mapped_column(Float, nullable=True)
    embeddings: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True, deferred=True)

    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)
    started_at: Mapped[datetime | None] = mapped_column(DateTime, nullable=True)
    finished_at: Mapped[datetime | None] = mapped_column(DateTime, nullable=True)

    # optimistic locking: the API and the scheduler both write runs; a write based on a stale
    # read fails (StaleDataError) and is redone on fresh data instead of undoing the other one
    version: Mapped[int] = mapped_column(Integer, nullable=False)
    __mapper_args__ = {"version_id_col": version}

    sweep: Mapped[Sweep] = relationship(back_populates="runs")

    @property
    def run_config(self) -> RunConfig:
        """The run's config: resolved (at submission), or as submitted where its dataset was
        missing then."""
        return RunConfig.model_validate(self.resolved_config or self.config)
