"""One trial, run in a background thread, with a state anyone can poll and a stop anyone can ask.

`TrialRunner` knows no Ray (the Ray actor in `worker.ray_backend` wraps it) and no database (the
controller reads `poll()`). It calls the core's `condt.experiment.run_experiment` with

* a checkpoint directory chosen by the controller, so a new attempt after a crash resumes from
  the last checkpoint (bit-exactly, see `condt.train`);
* one MLflow run per trial for all its attempts. The run carries the tag ``condt.run_key`` (the
  controller's unique key for the trial): the first attempt looks the key up and creates the run
  only if no run has it, so a crash between "MLflow run created" and "controller learnt its id"
  never leaves a second MLflow run behind. Resumed attempts log into the same run and the core
  skips metric steps already logged, so no point is duplicated;
* hooks for progress, checkpoints and a cooperative stop (checked every ``train.log_every``
  steps; the core writes a checkpoint and raises `TrainingCancelled`).
"""

from __future__ import annotations

import dataclasses
import os
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

RUN_KEY_TAG = "condt.run_key"
Phase = Literal["starting", "preparing", "running", "succeeded", "failed", "cancelled"]
TERMINAL_PHASES: frozenset[str] = frozenset({"succeeded", "failed", "cancelled"})
METRICS_REFRESH_S = 2.0  # the latest metric values are read back from MLflow at most this often


@dataclass(frozen=True)
class TrialSpec:
    """Everything a worker needs to run (or resume) one trial. Plain data, sent over Ray."""

    key: str  # unique per trial across controllers: "<controller instance>/<run id>"
    config: dict[str, Any]  # RunConfig fields (presets are resolved by the core)
    checkpoint_dir: str
    mlflow_run_id: str | None = None  # known after the first attempt created the run
    num_cpus: int = 1  # torch threads; the Ray actor reserves as many CPUs
    env: dict[str, str] = field(default_factory=dict)  # CONDT_HOME, MLFLOW_TRACKING_URI
    tags: dict[str, str] = field(default_factory=dict)  # extra MLflow tags (sweep and run ids)


@dataclass
class TrialState:
    """What `poll()` returns: a snapshot, safe to pickle."""

    phase: Phase = "starting"
    step: int = 0
    total_steps: int | None = None
    metrics: dict[str, float] = field(default_factory=dict)
    mlflow_run_id: str | None = None
    resolved_config: dict[str, Any] | None = None
    dataset_source: str | None = None
    resumed_from_step: int | None = None  # step this attempt started from (0: a fresh start)
    checkpoint_step: int | None = None
    torch_threads: int | None = None  # what the trial's process really uses
    runtime: dict[str, Any] | None = None  # `condt.train.Trainer.runtime`: CPU kernels, B_C
    error: str | None = None
    traceback: str | None = None
    pid: int = field(default_factory=os.getpid)
    started_at: float = field(default_factory=time.time)
    finished_at: float | None = None

    @property
    def done(self) -> bool:
        return self.phase in TERMINAL_PHASES


def _mlflow_client():
    from mlflow.tracking import MlflowClient

    from condt.tracking import tracking_uri

    return MlflowClient(tracking_uri=tracking_uri())


def find_mlflow_run(client, key: str) -> str | None:
    """The MLflow run tagged with this trial key, if an earlier attempt created one."""
    from condt.tracking import EXPERIMENT

    exp = client.get_experiment_by_name(EXPERIMENT)
    if exp is None:
        return None
    runs = client.search_runs([exp.experiment_id], filter_string=f"tags.`{RUN_KEY_TAG}` = '{key}'",
                              max_results=1)
    return runs[0].info.run_id if runs else None


class TrialRunner:
    """Runs `spec` in a daemon thread from construction on; `poll()` and `cancel()` are cheap."""

    def __init__(self, spec: TrialSpec, on_done: Callable[[TrialState], None] | None = None) -> None:
        self.spec = spec
        self._on_done = on_done
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._state = TrialState(mlflow_run_id=spec.mlflow_run_id)
        self._metrics_read_at = 0.0
        self._metrics_step = -1
        os.environ.update(spec.env)
        self._thread = threading.Thread(target=self._run, name=f"trial-{spec.key}", daemon=True)
        self._thread.start()

    # -- the controller's verbs ------------------------------------------------------------------
    def poll(self) -> TrialState:
        self._refresh_metrics()
        with self._lock:
            return dataclasses.replace(self._state, metrics=dict(self._state.metrics))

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

    def _refresh_metrics(self) -> None:
        """The latest value of every metric, read back from MLflow (the core logs them there)."""
        with self._lock:
            run_id, step = self._state.mlflow_run_id, self._state.step
        now = time.monotonic()
        if run_id is None or step == self._metrics_step or now - self._metrics_read_at < METRICS_REFRESH_S:
            return
        self._metrics_read_at, self._metrics_step = now, step
        try:
            metrics = dict(_mlflow_client().get_run(run_id).data.metrics)
        except Exception:  # a transient read error only delays the numbers shown
            return
        self._update(metrics=metrics)

    def _prepare(self, config) -> str:
        """The trial's MLflow run id: the one given, the one tagged with our key, or a new one.

        A new run is created exactly as the core creates it (params = the resolved config, tags
        variant/dataset/seed/source/git), then tagged with the trial key.
        """
        client = _mlflow_client()
        run_id = self.spec.mlflow_run_id or find_mlflow_run(client, self.spec.key)
        if run_id is not None:
            return run_id
        from condt.data.registry import load_dataset
        from condt.tracking import MLflowRun
        from condt.train import Trainer

        dataset = load_dataset(config.dataset)
        resolved = Trainer(config, dataset).cfg
        self._update(resolved_config=resolved.model_dump(mode="json"), dataset_source=dataset.source,
                     total_steps=resolved.train.pretrain_steps + resolved.train.steps)
        tracker = MLflowRun(resolved, dataset.summary())
        client.set_tag(tracker.run_id, RUN_KEY_TAG, self.spec.key)
        for name, value in self.spec.tags.items():
            client.set_tag(tracker.run_id, name, value)
        return tracker.run_id

    def _on_progress(self, step: int, total: int) -> None:
        with self._lock:
            if self._state.resumed_from_step is None:
                self._state.resumed_from_step = step - 1
            self._state.step, self._state.total_steps = step, total

    def _on_checkpoint(self, step: int, path: Path) -> None:
        self._update(checkpoint_step=step)

    def _run(self) -> None:
        from condt.config import RunConfig
        from condt.train import TrainingCancelled

        try:
            import torch

            torch.set_num_threads(self.spec.num_cpus)  # oversubscribed threads cost dearly
            self._update(torch_threads=torch.get_num_threads())
            config = RunConfig.model_validate(self.spec.config)
            self._update(phase="preparing")
            run_id = self._prepare(config)
            self._update(mlflow_run_id=run_id, phase="running")
            if self._stop.is_set():
                raise TrainingCancelled("stopped before training started")
            from condt.experiment import run_experiment

            result, _ = run_experiment(
                config, checkpoint_dir=Path(self.spec.checkpoint_dir), mlflow_run_id=run_id,
                extra_hooks={"on_progress": self._on_progress, "on_checkpoint": self._on_checkpoint,
                             "should_stop": self._stop.is_set,
                             "on_start": lambda facts: self._update(runtime=facts)})
            with self._lock:
                if self._state.resumed_from_step is None:  # resumed from a final checkpoint
                    self._state.resumed_from_step = result.steps
                self._state.step = self._state.total_steps = result.steps
                self._state.resolved_config = result.config.model_dump(mode="json")
                self._state.phase = "succeeded"
        except TrainingCancelled:
            self._update(phase="cancelled")
        except Exception as exc:  # the trial's own failure: reported, never retried blindly
            from condt.data.registry import DatasetNotAvailable, UnknownDatasetName

            known = isinstance(exc, (DatasetNotAvailable, UnknownDatasetName))
            self._update(phase="failed", error=str(exc) if known else f"{type(exc).__name__}: {exc}",
                         traceback="".join(traceback.format_exc(limit=-12)))
        finally:
            self._metrics_step = -1
            self._metrics_read_at = 0.0
            self._refresh_metrics()
            self._update(finished_at=time.time())
            if self._on_done is not None:
                self._on_done(self.poll())
