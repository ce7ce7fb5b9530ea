"""Reconciliation of runs with trials: each active run's trial (on a Ray runner actor,
`worker.ray_backend`) made to follow its row. A run's `actor_name` names its attempt's trial.

One small transaction per run per tick (`Reconciler.step`); how the row changes is
`service.transitions` (pure, tested without Ray). After a restart, `Reconciler.reattach` holds
every live trial an active run wants and kills ours that no run wants."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session
from sqlalchemy.orm.exc import StaleDataError

from condt import mlflow_names as names
from condt.paths import condt_home
from condt.records import TrialSpec, TrialState
from condt.tracking import find_run, mark_killed, tag_stopped, tracking_uri
from service import mlflow_reader
from service.core.config import Settings
from service.db import Database
from service.models import ACTIVE_STATUSES, TERMINAL_STATUSES, Run, utcnow
from service.transitions import (
    copy_progress,
    needs,
    on_report,
    resources_problem,
    set_changed,
    succeed,
    worker_gone,
)
from worker import RayBackend, TrialHandle, WorkerLost

log = logging.getLogger("condt.service.scheduler")
After = list[Callable[[], None]]
KILL_CONFIRM_S = 30.0  # a killed trial that never reports its death is forgotten after this


@dataclass
class Tracked:
    """The live trial of one run, as the scheduler holds it."""

    handle: TrialHandle
    started: bool = False  # the trial has reported at least once (it runs, not waits)
    stop_deadline: float | None = None  # cooperative stop asked; kill after this
    killed_at: float | None = None
    stall_checked_at: float | None = None  # when a poll that did not come back was last looked into


class Reconciler:
    """The live trials of this controller's runs, and the steps that make them follow the rows.

    `judge(run, state)` is told of each report of a running run (early stopping), `rolled_back`
    of a run whose step was rolled back, `report` of what went wrong; `resources` is the
    cluster's, refreshed by the scheduler."""

    def __init__(self, db: Database, settings: Settings, backend: RayBackend, *,
                 judge: Callable[[Run, TrialState], None], rolled_back: Callable[[int], None],
                 report: Callable[[str], None], clock: Callable[[], float],
                 child_tags: Callable[[Run], dict[str, str]] = lambda run: {}) -> None:
        self.db, self.settings, self.backend = db, settings, backend
        self.judge, self.rolled_back, self.report, self.clock = judge, rolled_back, report, clock
        self.child_tags = child_tags  # the MLflow tags that make a trial its sweep's child
        self.tracked: dict[int, Tracked] = {}
        self.resources: dict[str, float] = {}

    @property
    def instance(self) -> str:
        return self.db.instance_id

    @property
    def owner(self) -> str:
        """The prefix of every name this instance gives on Ray: its trials' and its runners'."""
        return f"condt-{self.instance}"

    def actor_name(self, run: Run) -> str:
        return f"{self.owner}-run{run.id}-a{run.attempts}"

    def run_key(self, run: Run) -> str:
        return f"{self.instance}/{run.id}"

    def reattach(self) -> None:
        """After a (re)start: hold every live trial of an active run; kill ours that no run wants.
        Active runs whose trial is gone are handled by their next step (`_work_gone`)."""
        self.backend.owner = self.owner  # the runners it starts, and finds, are this instance's
        try:
            live = self.backend.live_names()
            with self.db.session() as s:
                wanted = {run.actor_name: run.id for run in s.scalars(select(Run).where(
                    Run.status.in_(ACTIVE_STATUSES), Run.actor_name.is_not(None)))}
            for name, run_id in wanted.items():
                handle = self.backend.attach(name) if name in live else None
                if handle is not None:
                    self.tracked[run_id] = Tracked(handle)
                    log.info("run %s: re-attached to its live trial %s", run_id, name)
            for name in live:
                if name.startswith(f"{self.owner}-") and name not in wanted:
                    log.info("killing trial %s: no active run wants it", name)
                    self.backend.kill_named(name)
        except Exception as exc:
            self.report(f"reconcile: {type(exc).__name__}: {exc}")
            log.exception("reconcile failed")

    def step(self, run_id: int) -> None:
        """One run: its row read, its actor acted on, the row committed; the side effects on Ray
        that depend on the write happen only after its commit."""
        with self.db.session() as s:
            run = s.get(Run, run_id)
            tracked = self.tracked.get(run_id)
            if run is None:  # deleted from the database: stop its work
                if tracked is not None:
                    self.backend.kill(tracked.handle)
                    self.tracked.pop(run_id, None)
                return
            try:
                after = self._advance(s, run, tracked)
                s.commit()
            except StaleDataError:  # the API changed this run meanwhile: look again next tick
                s.rollback()
                self.rolled_back(run_id)
                return
            except Exception as exc:
                s.rollback()
                self.report(f"run {run_id}: {type(exc).__name__}: {exc}")
                log.exception("run %s: scheduler step failed", run_id)
                return
        for action in after:
            action()

    def _advance(self, s: Session, run: Run, tracked: Tracked | None) -> After:
        if tracked is not None and (run.status in TERMINAL_STATUSES or run.actor_name != tracked.handle.name):
            return self._stop_work(run, tracked)
        if run.status not in ACTIVE_STATUSES:
            return []
        if run.actor_name is None:
            self._submit(s, run)
            return []
        if tracked is None:  # after a restart: the actor was not found alive by `reattach`
            handle = self.backend.attach(run.actor_name)
            if handle is None:
                return self._work_gone(run, "the controller restarted and the run's trial is gone",
                                       failure=False)
            tracked = self.tracked[run.id] = Tracked(handle)
        try:
            state = self.backend.poll(tracked.handle)
        except WorkerLost as exc:
            return [lambda: self.tracked.pop(run.id, None)] + self._work_gone(run, str(exc), failure=True)
        if state is None:
            return self._if_stalled(run, tracked)
        tracked.started = True
        return self._apply(run, state, tracked)

    # -- transitions -------------------------------------------------------------------------------
    def _submit(self, s: Session, run: Run) -> None:
        cfg = run.run_config
        ask = needs(cfg, self.settings.cpus_per_run, run.sweep.resources,
                    cluster_gpus=self.resources.get("GPU", 0.0), gpus_per_run=self.settings.gpus_per_run)
        problem = resources_problem(ask.num_cpus, ask.num_gpus, self.resources, ask.memory)
        if problem:
            set_changed(run, error=problem)
            return
        run.attempts += 1
        run.actor_name = self.actor_name(run)
        s.commit()  # the attempt is on record before the work exists
        spec = TrialSpec(
            key=self.run_key(run), config=cfg, checkpoint_dir=run.checkpoint_dir,
            mlflow_run_id=run.mlflow_run_id, num_cpus=ask.num_cpus,
            env={"CONDT_HOME": str(condt_home()), "MLFLOW_TRACKING_URI": tracking_uri()},
            tags={names.SWEEP_ID: str(run.sweep_id), names.SERVICE_RUN_ID: str(run.id),
                  **self.child_tags(run)},
            submitted_at=time.time())
        try:
            handle = self.backend.submit(run.actor_name, spec, num_cpus=ask.num_cpus,
                                         num_gpus=ask.num_gpus, memory=ask.memory)
        except Exception as exc:
            run.actor_name = None
            run.error = f"could not submit to Ray ({type(exc).__name__}: {exc}); will try again"
            return
        self.tracked[run.id] = Tracked(handle)
        log.info("run %s: submitted attempt %s as %s", run.id, run.attempts, run.actor_name)

    def _worker(self, run: Run, state: TrialState, tracked: Tracked) -> dict[str, Any]:
        return {"actor": tracked.handle.name, "attempt": run.attempts, "pid": state.pid,
                "node": tracked.handle.node, "torch_threads": state.torch_threads,
                "runtime": state.runtime, "process_trial": state.process_trial}

    def _apply(self, run: Run, state: TrialState, tracked: Tracked) -> After:
        if on_report(run, state, self._worker(run, state, tracked)) == "done":
            log.info("run %s: %s", run.id, run.status)
            return [lambda: self._forget(run.id, kill=True)]
        self.judge(run, state)
        return []

    def _ended_in_mlflow(self, run: Run) -> bool:
        """Whether the run's trial ended in MLflow: then the row takes its end from there (its
        outcome, or its failure) and True."""
        mlflow_id = run.mlflow_run_id or find_run(mlflow_reader.client(), self.run_key(run))
        record = mlflow_reader.read_record(mlflow_id) if mlflow_id else None
        if mlflow_id:
            set_changed(run, mlflow_run_id=mlflow_id)
        if record is not None and record.outcome is not None:
            succeed(run, record.outcome, record.metrics)
            log.info("run %s: had finished (its MLflow run says so)", run.id)
            return True
        if record is not None and record.status == "FAILED" and record.error:
            set_changed(run, status="failed", error=record.error, finished_at=utcnow())
            return True
        return False

    def _if_stalled(self, run: Run, tracked: Tracked) -> After:
        """A poll that has not come back for `poll_stall_s`: waiting for resources (nothing in
        MLflow yet), or an answer Ray lost (seen under heavy load: the trial trained and ended in
        MLflow while its polls never returned, until the controller restarted). Looked into once
        per `poll_stall_s`: a trial that ended in MLflow ends the run from there; one that did
        not gets its trial looked up again by name, with a new poll."""
        waited, now = tracked.handle.poll_waiting_s(), self.clock()
        stall = self.settings.poll_stall_s
        last = tracked.stall_checked_at
        if waited < stall or (last is not None and now - last < stall):
            return []
        tracked.stall_checked_at = now
        if self._ended_in_mlflow(run):
            log.warning("run %s: its trial %s has not answered a poll for %.0f s; its MLflow "
                        "run has ended, and the run is taken from there", run.id, tracked.handle.name, waited)
            return [lambda: self._forget(run.id, kill=True)]
        if run.mlflow_run_id:  # training (its MLflow run exists) but silent: ask again, afresh
            fresh = self.backend.attach(tracked.handle.name)
            if fresh is not None:
                log.warning("run %s: its trial %s has not answered a poll for %.0f s; looked up "
                            "again by name", run.id, tracked.handle.name, waited)
                tracked.handle = fresh
        return []

    def _work_gone(self, run: Run, reason: str, *, failure: bool) -> After:
        """The run's trial is gone (its runner died). MLflow says whether the trial had finished;
        if not, resubmit."""
        if self._ended_in_mlflow(run):
            return []
        log.info("run %s: %s; resubmitting from its checkpoint", run.id, reason)
        worker_gone(run, reason, failure=failure, max_retries=self.settings.max_retries)
        return []

    def _stop_work(self, run: Run, tracked: Tracked) -> After:
        """The database no longer wants this trial (cancelled, or superseded by a retry)."""
        after = self._stop_or_kill(run, tracked)
        try:
            state = self.backend.poll(tracked.handle)
        except WorkerLost:
            return after + [lambda: self._forget(run.id, kill=False)]
        if state is not None and state.done:
            if run.status == "cancelled":
                copy_progress(run, state, self._worker(run, state, tracked))
            if run.status == "stopped" and run.mlflow_run_id and run.stop_reason:
                after.append(lambda rid=run.mlflow_run_id, why=run.stop_reason: self._tag_stopped(rid, why))
            return after + [lambda: self._forget(run.id, kill=True)]
        if tracked.killed_at is not None and self.clock() - tracked.killed_at > KILL_CONFIRM_S:
            return after + [lambda: self._forget(run.id, kill=False)]
        return after

    def _stop_or_kill(self, run: Run, tracked: Tracked) -> After:
        """A cooperative stop first (the trial checkpoints), a kill after `cancel_grace_s`; an
        trial still waiting for a runner is dropped at once (nothing to checkpoint)."""
        now, handle = self.clock(), tracked.handle
        if tracked.killed_at is not None:
            return []
        if not tracked.started:
            self.backend.kill(handle)
            tracked.killed_at = now
        elif tracked.stop_deadline is None:
            self.backend.cancel(handle)
            tracked.stop_deadline = now + self.settings.cancel_grace_s
        elif now > tracked.stop_deadline:
            log.info("run %s: did not stop within %.0f s; killing %s", run.id,
                     self.settings.cancel_grace_s, handle.name)
            self.backend.kill(handle)
            tracked.killed_at = now
            if run.status == "cancelled" and run.mlflow_run_id:
                return [lambda rid=run.mlflow_run_id: mark_killed(rid)]
        return []

    def _tag_stopped(self, mlflow_run_id: str, reason: str) -> None:
        try:
            tag_stopped(mlflow_run_id, reason)
        except Exception as exc:  # MLflow away: the reason is in the database all the same
            log.warning("could not tag MLflow run %s as stopped early: %s", mlflow_run_id, exc)

    def _forget(self, run_id: int, *, kill: bool) -> None:
        tracked = self.tracked.pop(run_id, None)
        if tracked is not None and kill:
            self.backend.kill(tracked.handle)
