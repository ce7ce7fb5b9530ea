"""One trial end to end: load the dataset, train, evaluate, log to MLflow, checkpoint.

`run_experiment` is the core's entry point; the CLI's `condt train` and (later) the Ray worker
call it. It is the only place that joins the training loop with MLflow.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from condt.config import RunConfig
from condt.data.registry import load_dataset
from condt.paths import runs_dir
from condt.train import Trainer, TrainHooks, TrainingCancelled, TrainResult


def run_experiment(config: RunConfig, *, progress: bool = False, track: bool = True,
                   checkpoint_dir: Path | None = None, mlflow_run_id: str | None = None,
                   extra_hooks: dict[str, Any] | None = None) -> tuple[TrainResult, str | None]:
    """Train one (variant, dataset, seed). Returns the result and the MLflow run id.

    With `checkpoint_dir` holding a checkpoint of the same config, training resumes from it and
    (with `mlflow_run_id`) keeps logging into the same MLflow run without duplicate points.
    """
    dataset = load_dataset(config.dataset)
    trainer = Trainer(config, dataset)
    ckpt_dir = checkpoint_dir
    tracker = None
    if track:
        from condt.tracking import MLflowRun

        tracker = MLflowRun(trainer.cfg, dataset.summary(), run_id=mlflow_run_id)
        tracker.log_runtime(trainer.runtime)
        if ckpt_dir is None:
            ckpt_dir = runs_dir() / tracker.run_id
    if ckpt_dir is not None and (ckpt_dir / "checkpoint.pt").exists():
        trainer.load_checkpoint(ckpt_dir / "checkpoint.pt")
    hooks = tracker.hooks(**(extra_hooks or {})) if tracker else TrainHooks(**(extra_hooks or {}))
    try:
        result = trainer.run(hooks, checkpoint_dir=ckpt_dir, progress=progress)
    except TrainingCancelled:
        if tracker is not None:
            tracker.cancel()
        raise
    except Exception as exc:
        if tracker is not None:
            tracker.fail(f"{type(exc).__name__}: {exc}")
        raise
    if tracker is not None:
        tracker.finish(result)
    return result, tracker.run_id if tracker else None
