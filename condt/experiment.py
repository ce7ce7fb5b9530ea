"""One trial end to end: prepare (config, dataset, MLflow run), train, evaluate, log, checkpoint.

Every way of running a trial goes through here: the CLI's `condt train` and the Ray worker call
`prepare` and then `run`; the service resolves a sweep's configs at submission with
`resolve_config`, so its workers receive configs that need nothing more.

* `resolve_config(config, facts)` (in `condt.presets`, which imports no torch, so the service
  resolves without it) is the one place where the presets meet the dataset (Atari's epoch length
  and the timestep table's rows depend on it); `condt.presets.resolve` is called nowhere else.
* `prepare(config)` loads the dataset, resolves the config if it is not resolved yet, chooses the
  device (`condt.devices`: 'auto' against the GPUs the trial reserved, if a scheduler says) and
  opens the trial's MLflow run (a new one, the one given, or the one carrying the trial's key).
* `run(prepared)` trains with the MLflow hooks plus the caller's, resumes from a checkpoint in
  `checkpoint_dir`, and closes the MLflow run as finished, killed (cancelled) or failed.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from condt import mlflow_names as names
from condt.config import RunConfig
from condt.data.registry import load_dataset
from condt.data.trajectories import OfflineDataset
from condt.devices import DeviceChoice, choose_device
from condt.paths import runs_dir
from condt.presets import resolve_config
from condt.train import Trainer, TrainHooks, TrainingCancelled, TrainResult

if TYPE_CHECKING:
    from condt.tracking import MLflowRun


@dataclass
class Prepared:
    """A trial ready to train: its resolved config, its dataset, its device and its MLflow run
    (if tracked)."""

    config: RunConfig
    dataset: OfflineDataset
    tracker: MLflowRun | None = None
    device: DeviceChoice | None = None  # None: the trainer chooses from config.device

    @property
    def run_id(self) -> str | None:
        return self.tracker.run_id if self.tracker else None


def prepare(config: RunConfig, *, dataset: OfflineDataset | None = None, track: bool = True,
            mlflow_run_id: str | None = None, run_key: str | None = None,
            tags: dict[str, str] | None = None, gpus_reserved: float | None = None) -> Prepared:
    """Load the dataset (unless given), resolve `config` unless it already is, choose the device
    (`gpus_reserved`: what the trial's scheduler reserved for it, None outside one; a device that
    is not there raises `condt.devices.DeviceUnavailable` before any run is opened) and open the
    MLflow run: `mlflow_run_id` re-attaches to that run; else `run_key` finds the run an earlier
    attempt made with that key, or makes one tagged with it (plus `tags`)."""
    dataset = dataset if dataset is not None else load_dataset(config.dataset)
    if config.unresolved():
        config = resolve_config(config, dataset)
    device = choose_device(config.device, gpus_reserved)
    tracker = None
    if track:
        from condt.tracking import MLflowRun

        tracker = MLflowRun(config, dataset.summary(), run_id=mlflow_run_id, key=run_key, tags=tags,
                            dataset=dataset)
    return Prepared(config, dataset, tracker, device)


def run(prepared: Prepared, *, checkpoint_dir: Path | None = None, hooks: TrainHooks | None = None,
        progress: bool = False, started_at: float | None = None,
        submitted_at: float | None = None) -> TrainResult:
    """Train the prepared trial. A checkpoint in `checkpoint_dir` (default: the MLflow run's
    directory under `$CONDT_HOME/runs`) is resumed from; the MLflow run then skips the metric
    steps it already holds, so no point is logged twice. `started_at` (``time.time()``): when the
    trial's work began (its process's start, for a Ray actor); the seconds from then to the
    training loop are logged as ``time/start_seconds``, and from `submitted_at` (when it was
    asked for) to `started_at` as ``time/queued_seconds``."""
    trainer = Trainer(prepared.config, prepared.dataset, prepared.device)
    tracker = prepared.tracker
    if checkpoint_dir is None and tracker is not None:
        checkpoint_dir = runs_dir() / tracker.run_id
    if checkpoint_dir is not None and (checkpoint_dir / "checkpoint.pt").exists():
        trainer.load_checkpoint(checkpoint_dir / "checkpoint.pt")
    hooks = hooks or TrainHooks()
    if tracker is not None:
        tracker.log_runtime(trainer.runtime)
        hooks = tracker.wrap(hooks)
    if started_at is not None:
        hooks = _with_start_time(hooks, trainer, started_at, submitted_at)
    try:
        result = trainer.run(hooks, checkpoint_dir=checkpoint_dir, progress=progress)
    except TrainingCancelled:
        if tracker is not None:
            tracker.cancel()
        raise
    except Exception as exc:
        if tracker is not None:
            tracker.fail(f"{type(exc).__name__}: {exc}")
        raise
    if tracker is not None:
        tracker.finish(result, trainer)
    return result


def _with_start_time(hooks: TrainHooks, trainer: Trainer, started_at: float,
                     submitted_at: float | None) -> TrainHooks:
    """`hooks` whose `on_start` also reports ``time/start_seconds`` (and ``time/queued_seconds``)
    through `on_metrics`."""
    def on_start(facts: dict) -> None:
        times = {names.TIME_START: round(time.time() - started_at, 3)}
        if submitted_at is not None:
            times[names.TIME_QUEUED] = round(max(started_at - submitted_at, 0.0), 3)
        if hooks.on_start:
            hooks.on_start(facts)
        if hooks.on_metrics:
            hooks.on_metrics(trainer.step_count, times)
    return dataclasses.replace(hooks, on_start=on_start)
