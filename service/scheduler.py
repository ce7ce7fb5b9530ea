"""The scheduler: makes Ray follow the database, and survives its own death.

The database holds the desired state (a run is queued, running, or finished); a thread in the
controller turns it into Ray work, one small transaction per run per tick:

* **submit** a queued run: first persist its attempt number and actor name (its checkpoint
  directory was stored at submission), *then* create the actor. Everything queued is submitted at
  once; Ray starts each actor when its CPUs free up, so the cluster bounds the concurrency.
* **poll** every live actor (non-blocking) and copy progress, latest metrics and the MLflow run
  id into the row; a finished trial reports its numbers itself (`worker.trial.TrialOutcome`).
  How the row changes is `service.transitions` (pure, tested without Ray).
* **stop** work the database no longer wants (a cancelled run, or an old attempt of a retried
  run): a cooperative stop first (the trial checkpoints), a kill after ``cancel_grace_s``. A new
  attempt is never submitted while the previous one may still be alive.
* **worker lost** (its process or node died): resubmit, resuming from the checkpoint into the
  same MLflow run, up to ``max_retries`` times; then `failed` with the reason.

After a restart, `reconcile` re-attaches to every actor that is still alive (a persistent
cluster keeps detached actors through a controller crash) and kills actors no run wants. Runs
whose actor is gone (the embedded Ray dies with the controller) are looked up in MLflow first: a
trial that had finished is collected, not rerun; the others are resubmitted from their checkpoint
without counting as a failure. So no run is lost, none trains twice to completion, and MLflow
never gets a duplicate point (the core skips steps already logged on resume).

Writes race with the API's (a cancel arriving mid-tick): rows carry a version column, a stale
write raises `StaleDataError`, and the tick simply looks at that run again next time. Side
effects on Ray that depend on a write happen only after its commit.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session, object_session
from sqlalchemy.orm.exc import StaleDataError

from condt.paths import condt_home
from condt.tracking import find_run, tracking_uri
from service import mlflow_reader
from service.core.config import Settings
from service.db import Database
from service.mlflow_parent import SweepParents
from service.models import ACTIVE_STATUSES, TERMINAL_STATUSES, Run, Sweep, utcnow
from service.search_runs import Stop, advance, early_stop, needs_advance, search_finished, stop_configuration
from service.transitions import (
    copy_progress,
    needs,
    on_report,
    resources_problem,
    set_changed,
    succeed,
    worker_gone,
)
from worker.ray_backend import EmbeddedRayFailed, EmbeddedRayTimeout, RayBackend, TrialHandle, WorkerLost
from worker.trial import TrialSpec, TrialState

log = logging.getLogger("condt.service.scheduler")
After = list[Callable[[], None]]
KILL_CONFIRM_S = 30.0  # a killed actor that never reports its death is forgotten after this
RAY_INFO_EVERY_S = 5.0
SLOW_CONNECT_S = 15.0  # a cluster that has not answered by then is reported on every page
CLUSTER_HINT = ("Check that it runs and that RAY_ADDRESS (and its auth token) are right, or unset "
                "RAY_ADDRESS to start an embedded Ray")


def problem_of(status: dict[str, Any]) -> str | None:
    """The message a status carries when runs cannot start (Ray unreachable, the scheduler failed)."""
    return status.get("last_error") if status.get("state") in ("connecting", "error", "failed") else None


@dataclass
class Tracked:
    """A live Ray actor of one run, as the scheduler holds it."""

    handle: TrialHandle
    started: bool = False  # the actor has reported at least once (it runs, not waits)
    stop_deadline: float | None = None  # cooperative stop asked; kill after this
    killed_at: float | None = None


class Scheduler:
    def __init__(self, db: Database, settings: Settings, backend: RayBackend | None = None,
                 on_fatal: Callable[[str], None] | None = None) -> None:
        self.db = db
        self.on_fatal = on_fatal  # told when the scheduler cannot work at all (state "failed")
        self.settings = settings
        self.backend = backend or RayBackend(settings.ray_address, settings.ray_num_cpus,
                                             linger_s=settings.worker_linger_s)
        self.tracked: dict[int, Tracked] = {}
        self.state = "starting"
        self.last_error: str | None = None
        self._connecting_since: float | None = None
        self.last_tick: float | None = None
        self.ray_info: dict[str, Any] = {"connected": False}
        self._ray_info_at = 0.0
        self._resources: dict[str, float] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        # searches: the metric step each run was last judged at (ASHA), the run statuses each
        # Optuna search was last advanced on, and the searches with nothing more to do
        self._judged: dict[int, int] = {}
        self._search_seen: dict[int, tuple] = {}
        self._searches_done: set[int] = set()
        self.parents = SweepParents(db)  # each sweep's parent run in MLflow

    # -- lifecycle ---------------------------------------------------------------------------------
    def start(self) -> None:
        self._thread = threading.Thread(target=self._main, name="condt-scheduler", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 30.0) -> None:
        """Stop the loop; the scheduler thread itself shuts Ray down (a `ray.shutdown()` from
        another thread than the one that called `ray.init()` hangs)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)

    def status(self) -> dict[str, Any]:
        error = self.last_error
        if error is None and self.state == "connecting" and self.backend.address:
            waited = time.monotonic() - (self._connecting_since or time.monotonic())
            if waited > SLOW_CONNECT_S:  # ray.init may hang for minutes before it raises
                error = (f"still connecting to the Ray cluster at {self.backend.address} after "
                         f"{waited:.0f} s. {CLUSTER_HINT}")
        return {"state": self.state, "last_error": error,
                "last_tick_age_s": None if self.last_tick is None else round(time.time() - self.last_tick, 2),
                "tracked_actors": len(self.tracked), "ray": self.ray_info}

    def problem(self) -> str | None:
        """What keeps runs from starting now (Ray unreachable, or the scheduler failed), if anything."""
        return problem_of(self.status())

    def _main(self) -> None:
        try:
            self._loop()
        finally:
            try:
                self.backend.shutdown()
            except Exception:
                log.exception("ray shutdown failed")
            if self.state != "failed":  # a failed scheduler keeps saying why
                self.state = "stopped"

    def _loop(self) -> None:
        self.state, self._connecting_since = "connecting", time.monotonic()
        while not self._stop.is_set():
            try:
                self.backend.connect()
                break
            except EmbeddedRayFailed as exc:  # retrying would fail the same way: say why, stop
                self._fail(str(exc))
                return
            except EmbeddedRayTimeout as exc:  # a busy machine: it will start when it can
                self.state, self.last_error = "error", f"{exc}; trying again every 5 s"
                log.error(self.last_error)
                self._stop.wait(5.0)
            except Exception as exc:  # a cluster that may come back
                self.state = "error"
                self.last_error = (f"cannot reach the Ray cluster at {self.backend.address} "
                                   f"({type(exc).__name__}: {exc}); retrying every 5 s. {CLUSTER_HINT}")
                log.error(self.last_error)
                self._stop.wait(5.0)
        while not self._stop.is_set():
            try:
                mlflow_reader.ensure_store()
                break
            except Exception as exc:
                self.state = "error"
                self.last_error = (f"cannot open the MLflow store {tracking_uri()} "
                                   f"({type(exc).__name__}: {exc}); retrying every 5 s")
                log.error(self.last_error)
                self._stop.wait(5.0)
        if self._stop.is_set():
            return
        self.state, self.last_error = "running", None
        self.reconcile()
        while not self._stop.is_set():
            self.tick()
            self._stop.wait(self.settings.poll_interval_s)

    def _fail(self, message: str) -> None:
        self.state, self.last_error = "failed", message
        log.error("the scheduler cannot run: %s", message)
        if self.on_fatal is not None:
            self.on_fatal(message)

    # -- the loop ----------------------------------------------------------------------------------
    @property
    def instance(self) -> str:
        return self.db.instance_id

    def actor_name(self, run: Run) -> str:
        return f"condt-{self.instance}-run{run.id}-a{run.attempts}"

    def run_key(self, run: Run) -> str:
        return f"{self.instance}/{run.id}"

    def reconcile(self) -> None:
        """After a (re)start: hold every live actor of an active run; kill ours that no run wants.
        Active runs whose actor is gone are handled by the next tick (`_work_gone`)."""
        try:
            live = self.backend.live_names()
            with self.db.session() as s:
                wanted = {}
                for run in s.scalars(select(Run).where(Run.status.in_(ACTIVE_STATUSES),
                                                       Run.actor_name.is_not(None))):
                    wanted[run.actor_name] = run.id
            for name, run_id in wanted.items():
                handle = self.backend.attach(name) if name in live else None
                if handle is not None:
                    self.tracked[run_id] = Tracked(handle)
                    log.info("run %s: re-attached to its live Ray actor %s", run_id, name)
            for name in live:
                if name.startswith(f"condt-{self.instance}-") and name not in wanted:
                    log.info("killing Ray actor %s: no active run wants it", name)
                    self.backend.kill_named(name)
        except Exception as exc:
            self.last_error = f"reconcile: {type(exc).__name__}: {exc}"
            log.exception("reconcile failed")

    def tick(self) -> None:
        try:
            self._refresh_ray_info()
            self.parents.tick(self.ray_info)  # before any submission: children name their parent
            with self.db.session() as s:
                ids = set(s.scalars(select(Run.id).where(Run.status.in_(ACTIVE_STATUSES))))
            for run_id in sorted(ids | set(self.tracked)):
                if self._stop.is_set():
                    break
                self._step_run(run_id)
            self._advance_searches()
            self.last_tick = time.time()
        except Exception as exc:  # the database is unreachable, Ray is down...: try again
            self.last_error = f"{type(exc).__name__}: {exc}"
            log.exception("scheduler tick failed")

    def _refresh_ray_info(self) -> None:
        now = time.monotonic()
        if now - self._ray_info_at >= RAY_INFO_EVERY_S:
            self._ray_info_at = now
            self.ray_info = self.backend.describe()
            self._resources = self.backend.cluster_resources()

    def _step_run(self, run_id: int) -> None:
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
                self._judged.pop(run_id, None)  # an early-stopping decision was rolled back too
                return
            except Exception as exc:
                s.rollback()
                self.last_error = f"run {run_id}: {type(exc).__name__}: {exc}"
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
        if tracked is None:  # after a restart: the actor was not found alive by `reconcile`
            handle = self.backend.attach(run.actor_name)
            if handle is None:
                return self._work_gone(run, "the controller restarted and the run's Ray actor is gone",
                                       failure=False)
            tracked = self.tracked[run.id] = Tracked(handle)
        try:
            state = self.backend.poll(tracked.handle)
        except WorkerLost as exc:
            return [lambda: self.tracked.pop(run.id, None)] + self._work_gone(run, str(exc), failure=True)
        if state is None:
            return []
        tracked.started = True
        return self._apply(run, state, tracked)

    def _advance_searches(self) -> None:
        """Optuna searches whose runs changed: tell the searcher what ended, make new configurations
        (their runs are submitted by the next tick)."""
        with self.db.session() as s:
            ids = s.scalars(select(Sweep.id).where(Sweep.search.is_not(None))).all()
        for sweep_id in ids:
            if sweep_id in self._searches_done or self._stop.is_set():
                continue
            with self.db.session() as s:
                sweep = s.get(Sweep, sweep_id)
                if sweep is None or not needs_advance(sweep):
                    self._searches_done.add(sweep_id)
                    continue
                seen = tuple((r.id, r.status) for r in sweep.runs)
                if self._search_seen.get(sweep_id) == seen:
                    continue
                try:
                    new = advance(s, sweep)
                    s.commit()
                except Exception as exc:
                    s.rollback()
                    self.last_error = f"search of sweep {sweep_id}: {type(exc).__name__}: {exc}"
                    log.exception("sweep %s: the search could not advance", sweep_id)
                    continue
                if new:
                    log.info("sweep %s: the searcher made %d runs (configuration %s)", sweep_id,
                             len(new), new[0].config_index)
                self._search_seen[sweep_id] = tuple((r.id, r.status) for r in sweep.runs)
                if search_finished(sweep):
                    self._searches_done.add(sweep_id)

    def _judge(self, run: Run, state: TrialState) -> Stop | None:
        """ASHA's verdict on a search run's newest result, once per new metric step."""
        if run.config_index is None or not state.metric_steps:
            return None
        newest = max(state.metric_steps.values())
        if self._judged.get(run.id) == newest:
            return None
        self._judged[run.id] = newest
        return early_stop(run, state.metrics, state.metric_steps)

    # -- transitions -------------------------------------------------------------------------------
    def _submit(self, s: Session, run: Run) -> None:
        cfg = run.run_config
        num_cpus, num_gpus = needs(cfg, self.settings.cpus_per_run)
        problem = resources_problem(num_cpus, num_gpus, self._resources)
        if problem:
            set_changed(run, error=problem)
            return
        run.attempts += 1
        run.actor_name = self.actor_name(run)
        s.commit()  # the attempt is on record before the work exists
        spec = TrialSpec(
            key=self.run_key(run), config=cfg, checkpoint_dir=run.checkpoint_dir,
            mlflow_run_id=run.mlflow_run_id, num_cpus=num_cpus,
            env={"CONDT_HOME": str(condt_home()), "MLFLOW_TRACKING_URI": tracking_uri()},
            tags={"condt.sweep_id": str(run.sweep_id), "condt.service_run_id": str(run.id),
                  **self.parents.child_tags(run)})
        try:
            handle = self.backend.submit(run.actor_name, spec, num_cpus=num_cpus, num_gpus=num_gpus)
        except Exception as exc:
            run.actor_name = None
            run.error = f"could not submit to Ray ({type(exc).__name__}: {exc}); will try again"
            return
        self.tracked[run.id] = Tracked(handle)
        log.info("run %s: submitted attempt %s as %s", run.id, run.attempts, run.actor_name)

    def _worker(self, run: Run, state: TrialState, tracked: Tracked) -> dict[str, Any]:
        return {"actor": tracked.handle.name, "attempt": run.attempts, "pid": state.pid,
                "node": tracked.handle.node, "torch_threads": state.torch_threads,
                "runtime": state.runtime}

    def _apply(self, run: Run, state: TrialState, tracked: Tracked) -> After:
        if on_report(run, state, self._worker(run, state, tracked)) == "done":
            log.info("run %s: %s", run.id, run.status)
            return [lambda: self._forget(run.id, kill=True)]
        stop = self._judge(run, state)
        if stop is not None:  # the next tick stops their actors (a checkpoint, then the end)
            stopped = stop_configuration(object_session(run), run, stop)
            log.info("runs %s: %s", ", ".join(str(r.id) for r in stopped), stop.reason)
        return []

    def _work_gone(self, run: Run, reason: str, *, failure: bool) -> After:
        """The run's actor is dead. MLflow says whether the trial had finished; if not, resubmit."""
        mlflow_id = run.mlflow_run_id or find_run(mlflow_reader.client(), self.run_key(run))
        record = mlflow_reader.read_record(mlflow_id) if mlflow_id else None
        if mlflow_id:
            set_changed(run, mlflow_run_id=mlflow_id)
        if record is not None and record.outcome is not None:
            succeed(run, record.outcome, record.metrics)
            log.info("run %s: had finished (its MLflow run says so)", run.id)
            return []
        if record is not None and record.status == "FAILED" and record.error:
            set_changed(run, status="failed", error=record.error, finished_at=utcnow())
            return []
        log.info("run %s: %s; resubmitting from its checkpoint", run.id, reason)
        worker_gone(run, reason, failure=failure, max_retries=self.settings.max_retries)
        return []

    def _stop_work(self, run: Run, tracked: Tracked) -> After:
        """The database no longer wants this actor (cancelled, or superseded by a retry)."""
        now = time.monotonic()
        handle = tracked.handle
        after: After = []
        if tracked.killed_at is None:
            if not tracked.started:  # still waiting for resources: nothing to checkpoint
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
                    after.append(lambda rid=run.mlflow_run_id: mlflow_reader.mark_killed(rid))
        try:
            state = self.backend.poll(handle)
        except WorkerLost:
            return after + [lambda: self._forget(run.id, kill=False)]
        if state is not None and state.done:
            if run.status == "cancelled":
                copy_progress(run, state, self._worker(run, state, tracked))
            if run.status == "stopped" and run.mlflow_run_id and run.stop_reason:
                after.append(lambda rid=run.mlflow_run_id, why=run.stop_reason: self._tag_stopped(rid, why))
            return after + [lambda: self._forget(run.id, kill=True)]
        if tracked.killed_at is not None and now - tracked.killed_at > KILL_CONFIRM_S:
            return after + [lambda: self._forget(run.id, kill=False)]
        return after

    def _tag_stopped(self, mlflow_run_id: str, reason: str) -> None:
        try:
            mlflow_reader.tag_stopped(mlflow_run_id, reason)
        except Exception as exc:  # MLflow away: the reason is in the database all the same
            log.warning("could not tag MLflow run %s as stopped early: %s", mlflow_run_id, exc)

    def _forget(self, run_id: int, *, kill: bool) -> None:
        tracked = self.tracked.pop(run_id, None)
        if tracked is not None and kill:
            self.backend.kill(tracked.handle)
