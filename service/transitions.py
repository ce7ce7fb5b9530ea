"""How a run's row follows its trial: the scheduler's state transitions as pure functions.

No Ray and no database session here: each function takes a run row (a `service.models.Run`,
attached or not) and what was observed of its trial, and changes the row's fields. The scheduler
(`service.scheduler`) does the observing and the committing; tests drive these functions with
plain objects (tests/service/test_transitions.py).

Statuses: ``queued`` → ``running`` (its actor reported) → ``succeeded`` | ``failed`` |
``cancelled``. A lost worker sends the run back to ``queued`` (resumed from its checkpoint)
until ``max_retries`` losses, then ``failed``.
"""

from __future__ import annotations

from typing import Any, Literal

from condt.config import RunConfig
from condt.records import TrialOutcome, TrialState
from service.jsonsafe import clean
from service.models import Run, utcnow
from service.resources import Ask, ask_problem, trial_ask

Verdict = Literal["done", "running"]


def set_changed(obj: Any, **values: Any) -> None:
    """Assign only what changed: an unchanged row is not rewritten (nor its version bumped)."""
    for key, value in values.items():
        if getattr(obj, key) != value:
            setattr(obj, key, value)


def needs(config: RunConfig, cpus_per_run: int, resources: dict[str, Any] | None = None,
          cluster_gpus: float = 0.0, gpus_per_run: float = 1.0) -> Ask:
    """What the run's actor reserves (CPUs, GPUs, memory) under its sweep's `resources`
    (`service.resources`) on a cluster with `cluster_gpus` GPUs: by default train.threads (else
    the service's default) CPUs, `gpus_per_run` GPUs for a CUDA device and for 'auto' where the
    cluster has GPUs, and memory for Atari."""
    return trial_ask(config, cpus_per_run, resources, cluster_gpus, gpus_per_run)


def resources_problem(num_cpus: int, num_gpus: float, resources: dict[str, float],
                      memory: int | None = None) -> str | None:
    """Why the run can never start on this cluster, if it asks for more than the cluster has."""
    return ask_problem(Ask(num_cpus, num_gpus, memory), resources)


def copy_progress(run: Run, state: TrialState, worker: dict[str, Any]) -> None:
    """Progress, latest metrics (merged: a resumed attempt reports only what it logged since) and
    where the trial runs."""
    values: dict[str, Any] = {"step": state.step, "worker": worker}
    if state.total_steps:
        values["total_steps"] = state.total_steps
    if state.metrics:
        values["latest_metrics"] = clean({**(run.latest_metrics or {}), **state.metrics})
    for key in ("mlflow_run_id", "dataset_source", "resumed_from_step"):
        if getattr(state, key) is not None:
            values[key] = getattr(state, key)
    set_changed(run, **values)


def on_report(run: Run, state: TrialState, worker: dict[str, Any]) -> Verdict:
    """The trial reported `state`: copy it; "done" when it has ended (its actor can go)."""
    copy_progress(run, state, worker)
    if run.status == "queued":  # the actor got its resources and reports
        set_changed(run, status="running", started_at=run.started_at or utcnow(), error=None)
    if state.phase == "succeeded" and state.outcome is not None:
        succeed(run, state.outcome)
        return "done"
    if state.phase == "failed":
        set_changed(run, status="failed", error=state.error, error_detail=state.traceback,
                    finished_at=utcnow())
        return "done"
    if state.phase == "cancelled":
        set_changed(run, status="cancelled", finished_at=run.finished_at or utcnow())
        return "done"
    return "running"


def succeed(run: Run, outcome: TrialOutcome, metrics: dict[str, Any] | None = None) -> None:
    """The trial finished: keep the numbers the results pages aggregate."""
    total = run.total_steps or run.step
    set_changed(run, status="succeeded", finished_at=utcnow(), error=None, step=total,
                eval_history=clean(outcome.eval_history),
                normalized_history=clean(outcome.normalized_history),
                total_seconds=outcome.total_seconds,
                embeddings=clean(outcome.embeddings) if outcome.embeddings else None)
    if metrics:
        set_changed(run, latest_metrics=clean({**(run.latest_metrics or {}), **metrics}))
    if outcome.dataset_source:
        set_changed(run, dataset_source=outcome.dataset_source)


def worker_gone(run: Run, reason: str, *, failure: bool, max_retries: int) -> None:
    """The run's actor died before reporting an end (its MLflow run said nothing conclusive):
    back to the queue, resuming from its checkpoint, or `failed` after `max_retries` losses.
    `failure=False` (the controller restarted, the worker did nothing wrong) never counts."""
    if failure:
        run.failures += 1
        if run.failures > max_retries:
            set_changed(run, status="failed", actor_name=None, finished_at=utcnow(),
                        error=f"the worker died {run.failures} times (last: {reason}); "
                              f"POST /api/runs/{run.id}/retry to try again")
            return
        error = (f"worker lost ({reason}); resubmitted, resuming from its last checkpoint "
                 f"(retry {run.failures} of {max_retries})")
    else:
        error = None
    set_changed(run, status="queued", actor_name=None, error=error)
