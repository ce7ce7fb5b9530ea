"""The scheduler: makes Ray follow the database, and survives its own death.

The database holds the desired state (a run is queued, running, or finished); a thread in the
controller turns it into Ray work, one small transaction per run per tick:

* **submit** a queued run: first persist its attempt number and actor name (its checkpoint
  directory was stored at submission), *then* create the actor. Everything queued is submitted at
  once; Ray starts each actor when its CPUs free up, so the cluster bounds the concurrency.
* **poll** every live actor (non-blocking) and copy progress, latest metrics and the MLflow run
  id into the row; a finished trial reports its numbers itself (`condt.records.TrialOutcome`).
  How the row changes is `service.transitions` (pure, tested without Ray).
* **stop** work the database no longer wants (a cancelled run, or an old attempt of a retried
  run): a cooperative stop first (the trial checkpoints), a kill after ``cancel_grace_s``. A new
  attempt is never submitted while the previous one may still be alive.
* **worker lost** (its process or node died): resubmit, resuming from the checkpoint into the
  same MLflow run, up to ``max_retries`` times; then `failed` with the reason.

After a restart, `reattach` re-attaches to every trial that is still alive (a persistent
cluster keeps the detached runner actors through a controller crash) and kills trials no run
wants. Runs whose trial is gone (the embedded Ray dies with the controller) are looked up in
MLflow first: a trial that had finished is collected, not rerun; the others are resubmitted from
their checkpoint without counting as a failure. So no run is lost, none trains twice to completion, and MLflow
never gets a duplicate point (the core skips steps already logged on resume).

Writes race with the API's (a cancel arriving mid-tick): rows carry a version column, a stale
write raises `StaleDataError`, and the tick simply looks at that run again next time. Side
effects on Ray that depend on a write happen only after its commit.

The jobs are apart: `connection` (Ray and the MLflow store, one retry helper), `trials` (the
reconciliation of runs with their trials), `searches` (driving the searches), and `loop` (the
`Scheduler` that runs them in its thread). `service.scheduler_process` runs it in a process of
its own.
"""

from __future__ import annotations

from service.scheduler.loop import Scheduler, problem_of

__all__ = ["Scheduler", "problem_of"]
