"""The service's settings, from the environment (pydantic-settings).

Every field is read from ``CONDT_<FIELD>`` (e.g. ``CONDT_DATABASE_URL``), except the Ray address,
which is Ray's own ``RAY_ADDRESS``, and the MLflow store, which the core reads from
``MLFLOW_TRACKING_URI`` (default: SQLite under ``$CONDT_HOME``).
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from pydantic import AliasChoices, Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from condt.paths import condt_home


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="CONDT_", extra="ignore", populate_by_name=True)

    database_url: str | None = Field(
        None, description="any SQLAlchemy URL, e.g. postgresql+psycopg://user:pw@host/condt; "
        "default sqlite:///$CONDT_HOME/service.db")
    api_token: str | None = Field(
        None, description="when set, every mutating request needs 'Authorization: Bearer <token>'; "
        "set it before binding anything but 127.0.0.1")
    protect_reads: bool = Field(False, description="every route and page needs the token too "
                                "(CONDT_API_TOKEN); browsers give it once on /login")
    max_grid_size: int = Field(500, ge=1, description="most runs one sweep may hold")
    max_retries: int = Field(2, ge=0, description="resubmissions of a run whose worker died")
    cpus_per_run: int = Field(1, ge=1, description="Ray CPUs (and torch threads) per run when the "
                              "run config leaves train.threads unset")
    gpus_per_run: float = Field(1.0, ge=0, description="Ray GPUs per run of device 'cuda', and of "
                                "'auto' on a cluster with GPUs, when the sweep leaves "
                                "resources.gpus_per_trial unset (0.25: four runs share a GPU)")
    checkpoint_every: int = Field(500, ge=1, description="train.checkpoint_every for runs whose "
                                  "config does not set it, so a lost worker resumes from somewhere")
    checkpoint_root: Path | None = Field(
        None, description="where runs keep their checkpoints: a path every Ray node sees at the "
        "same place (a resubmitted run may land on another node); default $CONDT_HOME/runs/service")
    ray_address: str | None = Field(
        None, validation_alias=AliasChoices("RAY_ADDRESS", "CONDT_RAY_ADDRESS"),
        description="an existing Ray cluster ('auto', 'ray://head:10001', 'head:6379'); "
        "unset: start an embedded local Ray")
    ray_num_cpus: int | None = Field(None, ge=1, description="CPUs of the embedded Ray (default: all)")
    scheduler: bool = Field(True, description="run the scheduler with this API (off: API only)")
    scheduler_process: bool = Field(True, description="`condt serve` runs the scheduler (Ray's "
                                    "driver) in a child process, so the API stays responsive "
                                    "while trials train; off: a thread of the API's process")
    scheduler_autogroup_nice: int | None = Field(
        19, ge=-20, le=19, description="the nice value the scheduler process gives its autogroup (its "
        "session: itself, Ray's services and the trials) where the kernel groups sessions "
        "(kernel.sched_autogroup_enabled = 1), so that the trials yield the CPU to the API; "
        "unset: leave it")
    poll_interval_s: float = Field(0.5, gt=0, le=60, description="scheduler tick")
    status_cache_s: float = Field(0.5, ge=0, le=60, description="how long GET /api/sweeps/{id} "
                                  "may serve a rendered status to pollers (0: never)")
    cancel_grace_s: float = Field(10.0, ge=0, description="how long a cancelled run may take to "
                                  "stop by itself before its Ray actor is killed")
    worker_linger_s: float = Field(600.0, ge=0, description="a runner (the Ray actor that runs trials "
                                   "one after another) keeps an ended trial's state this long for "
                                   "the controller to collect, and exits after this long without a "
                                   "call from any controller")
    worker_idle_s: float = Field(30.0, ge=0, description="a runner with nothing to run exits after "
                                 "this long, giving its reservation back to the cluster; until "
                                 "then the next trial of its shape starts in its warm process")
    poll_stall_s: float = Field(
        120.0, gt=0, description="a trial whose state poll has not come back for this long is "
        "looked up in MLflow (a trial that ended there is taken from its MLflow run) and its actor "
        "looked up again by name, every as many seconds; a trial still waiting for its resources "
        "has no MLflow run and is left as it is")
    sweeps_dir: Path | None = Field(None, description="the sweep files the form offers "
                                    "(default: the repo's sweeps/ folder, where it exists)")
    mlflow_ui_url: str | None = Field(None, description="base URL of an MLflow UI for run links")
    step_rates_file: Path | None = Field(
        None, description="the rate book the dry run's estimate prices from: this machine's "
        "measured step rates per kind of run and its calibration; default "
        "$CONDT_HOME/step_rates.json")
    ray_worker_niceness: int = Field(
        15, ge=-20, le=19, validation_alias=AliasChoices("RAY_worker_niceness"),
        description="the niceness Ray starts its workers, and so the trials, at (Ray's own "
        "variable); the estimate's step rates are measured at it too, so that on a shared machine "
        "they are timed with the trials' share of the CPU")

    @field_validator("gpus_per_run")
    @classmethod
    def _ray_gpus(cls, v: float) -> float:
        from service.resources import ray_gpus

        return ray_gpus(v, "CONDT_GPUS_PER_RUN")

    def resolved_checkpoint_root(self) -> Path:
        from condt.paths import runs_dir

        return self.checkpoint_root or runs_dir() / "service"

    def resolved_sweeps_dir(self) -> Path | None:
        if self.sweeps_dir is not None:
            return self.sweeps_dir
        here = Path(__file__).resolve().parents[2] / "sweeps"
        return here if here.is_dir() else None

    def resolved_step_rates_file(self) -> Path:
        return self.step_rates_file or condt_home() / "step_rates.json"

    def resolved_database_url(self) -> str:
        return self.database_url or f"sqlite:///{condt_home() / 'service.db'}"


@lru_cache
def get_settings() -> Settings:
    return Settings()
