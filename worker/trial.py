"""One trial, run in a background thread, with a state anyone can poll and a stop anyone can ask.

`TrialRunner` knows no Ray (the Ray actor in `worker.ray_backend` wraps it) and no database (the
controller reads `poll()`). It runs the core's one path for a trial, `condt.experiment.prepare`
then `condt.experiment.run`, with

* the config as the controller resolved it at submission (a `RunConfig`; an unresolved one is
  resolved by `prepare`, as `condt train` does), with the trial's own evaluation lanes
  (`trial_config`);
* a checkpoint directory chosen by the controller, so a new attempt after a crash resumes from
  the last checkpoint (bit-exactly, see `condt.train`);
* one MLflow run per trial for all its attempts, found by the trial's key (`condt.tracking`);
  resumed attempts log into the same run and skip the steps already logged, so no point is
  duplicated;
* hooks for progress, metrics, checkpoints and a cooperative stop (checked every
  ``train.log_every`` steps; the core writes a checkpoint and raises `TrainingCancelled`). The
  latest metrics come from the hooks, and a finished trial's numbers (`TrialOutcome`) from its
  result: the controller needs no MLflow read for either.

The records it fills (`TrialSpec`, `TrialState`, `TrialOutcome`) live in `condt.records`, which the
controller imports without this implementation.
"""

from __future__ import annotations

import dataclasses
import threading
import time
import traceback
from pathlib import Path
from typing import Any

from condt.config import RunConfig
from condt.records import TrialOutcome, TrialSpec, TrialState
from condt.settings import set_environment


def trial_config(config: RunConfig) -> RunConfig:
    """The config a trial trains with: ``eval.lanes: auto`` is one lane. A Ray worker runs
    threads of its own (the core worker's, gRPC's), so its evaluation stays in its process rather
    than forking lanes (`condt.eval_lanes`) unless the config asks for them."""
    return config.with_overrides({"eval.lanes": 1}) if config.eval.lanes == "auto" else config


class TrialRunner:
    """Runs `spec` in a daemon thread from construction on; `poll()` and `cancel()` are cheap."""

    def __init__(self, spec: TrialSpec, gpus_reserved: float | None = None,
                 started_at: float | None = None, process_trial: int = 1) -> None:
        """`gpus_reserved`: the GPUs the trial's scheduler reserved for it (its runner's share),
        which the device choice of ``device: 'auto'`` follows; None outside a scheduler.
        `process_trial`: this trial's number among those its process ran (`TrialState`)."""
        self.spec = spec
        # when the trial's work began (`time/start_seconds` counts from here): a runner's first
        # trial gives its process's start (when Ray placed it), a later one its hand-over, and
        # outside Ray it is this object's construction (a process Ray had started before the
        # trial was submitted counts from the submission)
        self.started_at = max(started_at or time.time(), spec.submitted_at or 0.0)
        self.gpus_reserved = gpus_reserved
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._state = TrialState(mlflow_run_id=spec.mlflow_run_id, process_trial=process_trial)
        set_environment(spec.env)
        self._thread = threading.Thread(target=self._run, name=f"trial-{spec.key}", daemon=True)
        self._thread.start()

    # -- the controller's verbs ------------------------------------------------------------------
    def poll(self) -> TrialState:
        with self._lock:
            return dataclasses.replace(self._state, metrics=dict(self._state.metrics),
                                       metric_steps=dict(self._state.metric_steps))

    def cancel(self) -> None:
        """Ask the trial to stop at its next check (it checkpoints first)."""
        self._stop.set()

    def join(self, timeout: float | None = None) -> bool:
        self._thread.join(timeout)
        return not self._thread.is_alive()

    # -- internals ---------------------------------------------------------------------------------
    def _update(self, **changes: Any) -> None:
        with self._lock:
            for key, value in changes.items():
                setattr(self._state, key, value)

    def _on_metrics(self, step: int, metrics: dict[str, float]) -> None:
        with self._lock:
            self._state.metrics.update(metrics)
            self._state.metric_steps.update(dict.fromkeys(metrics, step))

    def _on_eval(self, step: int, result) -> None:
        self._on_metrics(step, result.summary())

    def _on_progress(self, step: int, total: int) -> None:
        with self._lock:
            if self._state.resumed_from_step is None:
                self._state.resumed_from_step = step - 1
            self._state.step, self._state.total_steps = step, total

    def _on_checkpoint(self, step: int, path: Path) -> None:
        self._update(checkpoint_step=step)

    def _run(self) -> None:
        from condt.experiment import prepare, run
        from condt.train import TrainHooks, TrainingCancelled

        try:
            import torch

            torch.set_num_threads(self.spec.num_cpus)  # oversubscribed threads cost dearly
            self._update(torch_threads=torch.get_num_threads(), phase="preparing")
            prepared = prepare(trial_config(self.spec.config), mlflow_run_id=self.spec.mlflow_run_id,
                               run_key=self.spec.key, tags=self.spec.tags,
                               gpus_reserved=self.gpus_reserved)
            self._update(mlflow_run_id=prepared.run_id, phase="running",
                         dataset_source=prepared.dataset.source,
                         total_steps=prepared.config.train.total_steps)
            if self._stop.is_set():
                raise TrainingCancelled("stopped before training started")
            hooks = TrainHooks(on_metrics=self._on_metrics, on_eval=self._on_eval,
                               on_progress=self._on_progress, on_checkpoint=self._on_checkpoint,
                               should_stop=self._stop.is_set,
                               on_start=lambda facts: self._update(runtime=facts))
            result = run(prepared, checkpoint_dir=Path(self.spec.checkpoint_dir), hooks=hooks,
                         started_at=self.started_at, submitted_at=self.spec.submitted_at)
            with self._lock:
                if self._state.resumed_from_step is None:  # resumed from a final checkpoint
                    self._state.resumed_from_step = result.steps
                self._state.step = self._state.total_steps = result.steps
                self._state.metrics.update(result.time_metrics())
                self._state.outcome = TrialOutcome.from_evals(result.evals, result.total_seconds,
                                                              result.embeddings, prepared.dataset.source)
                self._state.phase = "succeeded"
        except TrainingCancelled:
            self._update(phase="cancelled")
        except Exception as exc:  # the trial's own failure: reported, never retried blindly
            from condt.data.registry import DatasetNotAvailable, UnknownDatasetName
            from condt.devices import DeviceUnavailable

            known = isinstance(exc, (DatasetNotAvailable, UnknownDatasetName, DeviceUnavailable))
            self._update(phase="failed", error=str(exc) if known else f"{type(exc).__name__}: {exc}",
                         traceback="".join(traceback.format_exc(limit=-12)))
        finally:
            self._update(finished_at=time.time())
