"""The service's tables (SQLAlchemy 2): sweeps, their runs, a key-value meta table, and the
results bundles imported from other instances (`service.bundles`).

Every change to them comes with a migration in service/migrations/versions (`service.db.upgrade`).

The database is the desired state: the scheduler makes Ray match it. A run row holds everything
needed to resume it on any controller — its config, checkpoint directory and MLflow run id — and
what the dashboard shows (progress, latest metrics) plus, once finished, the numbers the paper
tables aggregate (eval histories, run time), so results pages never wait on MLflow.

An imported sweep (`BundleSweep`) and its runs (`Run.origin` set) are read-only copies of another
instance's finished work: their metric histories are `BundleMetric` rows, not MLflow runs of this
store, and removing their bundle deletes them all.
"""

from __future__ import annotations

from datetime import datetime, timezone
from typing import Any

from sqlalchemy import JSON, DateTime, Float, ForeignKey, Integer, LargeBinary, String, Text, UniqueConstraint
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
    # an imported run: where it ran (bundle, source instance and ids, commit, machine); None: here
    origin: Mapped[dict[str, Any] | None] = mapped_column(JSON(none_as_null=True), nullable=True)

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


class Bundle(Base):
    """A results bundle imported from another instance (`service.bundles`): its sweeps are
    `BundleSweep` rows."""

    __tablename__ = "bundles"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(200))
    sha256: Mapped[str] = mapped_column(String(64))  # of the bundle's payload
    format_version: Mapped[int] = mapped_column(Integer)
    source_instance: Mapped[str] = mapped_column(String(64))
    exported_at: Mapped[datetime] = mapped_column(DateTime)
    imported_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)
    size: Mapped[int] = mapped_column(Integer)  # bytes of the file
    # what the listing shows: the exporter, the commits, machines and budgets of the runs
    summary: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)


class BundleSweep(Base):
    """An imported sweep: which bundle brought it and which sweep of which instance it was (a
    sweep is imported once: remove its bundle to import it again)."""

    __tablename__ = "bundle_sweeps"
    __table_args__ = (UniqueConstraint("source_instance", "source_sweep_id",
                                       name="uq_bundle_sweeps_source"),)

    sweep_id: Mapped[int] = mapped_column(ForeignKey("sweeps.id"), primary_key=True)
    bundle_id: Mapped[int] = mapped_column(ForeignKey("bundles.id"), index=True)
    source_instance: Mapped[str] = mapped_column(String(64))
    source_sweep_id: Mapped[int] = mapped_column(Integer)
    origin: Mapped[dict[str, Any]] = mapped_column(JSON)  # what the sweep's pages say of it


class BundleMetric(Base):
    """One metric's history of an imported run, as its MLflow run held it: [[step, value,
    timestamp ms], ...] in step order."""

    __tablename__ = "bundle_metrics"
    __table_args__ = (UniqueConstraint("run_id", "name", name="uq_bundle_metrics_run_name"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id"))
    name: Mapped[str] = mapped_column(String(250))
    points: Mapped[list[Any]] = mapped_column(JSON, deferred=True)
