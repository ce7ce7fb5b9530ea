"""The scheduler's loop: connect (`connection`), re-attach (`trials.Reconciler.reattach`), then
each tick step every active run (`trials.Reconciler.step`) and advance the searches
(`searches.SearchDriver`); its status for /api/health and the dashboard's banner."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

from sqlalchemy import select

from service.core.config import Settings
from service.db import Database
from service.mlflow_parent import SweepParents
from service.models import ACTIVE_STATUSES, Run
from service.scheduler import connection
from service.scheduler.searches import SearchDriver
from service.scheduler.trials import Reconciler
from worker import EmbeddedRayFailed, RayBackend

log = logging.getLogger("condt.service.scheduler")
RAY_INFO_EVERY_S = 5.0


def problem_of(status: dict[str, Any]) -> str | None:
    """The message a status carries when runs cannot start (Ray unreachable, the scheduler failed)."""
    return status.get("last_error") if status.get("state") in ("connecting", "error", "failed") else None


class Scheduler:
    def __init__(self, db: Database, settings: Settings, backend: RayBackend | None = None,
                 on_fatal: Callable[[str], None] | None = None) -> None:
        self.db = db
        self.on_fatal = on_fatal  # told when the scheduler cannot work at all (state "failed")
        self.settings = settings
        self.backend = backend or RayBackend(settings.ray_address, settings.ray_num_cpus,
                                             linger_s=settings.worker_linger_s,
                                             idle_s=settings.worker_idle_s)
        self.state = "starting"
        self.last_error: str | None = None
        self._connecting_since: float | None = None
        self.last_tick: float | None = None
        self.ray_info: dict[str, Any] = {"connected": False}
        self._ray_info_at = 0.0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.searches = SearchDriver(db, self._report, self._stop)
        self.parents = SweepParents(db)  # each sweep's parent run in MLflow
        self.trials = Reconciler(db, settings, self.backend, judge=self.searches.judge,
                                 rolled_back=self.searches.rolled_back, report=self._report,
                                 clock=time.monotonic, child_tags=self.parents.child_tags)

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
        if error is None and self.state == "connecting":
            error = connection.slow_connect_problem(self.backend.address, self._connecting_since)
        return {"state": self.state, "last_error": error,
                "last_tick_age_s": None if self.last_tick is None else round(time.time() - self.last_tick, 2),
                "tracked_actors": len(self.trials.tracked), "ray": self.ray_info}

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
        try:
            connected = connection.connect(self.backend, self._report_unconnected, self._stop)
        except EmbeddedRayFailed as exc:  # retrying would fail the same way: say why, stop
            self._fail(str(exc))
            return
        if not connected:
            return
        self.state, self.last_error = "running", None
        self.trials.reattach()
        while not self._stop.is_set():
            self.tick()
            self._stop.wait(self.settings.poll_interval_s)

    def _report(self, message: str) -> None:
        self.last_error = message

    def _report_unconnected(self, message: str) -> None:
        self.state, self.last_error = "error", message
        log.error(message)

    def _fail(self, message: str) -> None:
        self.state, self.last_error = "failed", message
        log.error("the scheduler cannot run: %s", message)
        if self.on_fatal is not None:
            self.on_fatal(message)

    # -- the loop ----------------------------------------------------------------------------------
    def tick(self) -> None:
        try:
            self._refresh_ray_info()
            self.parents.tick(self.ray_info)  # before any submission: children name their parent
            with self.db.session() as s:
                ids = set(s.scalars(select(Run.id).where(Run.status.in_(ACTIVE_STATUSES))))
            for run_id in sorted(ids | set(self.trials.tracked)):
                if self._stop.is_set():
                    break
                self.trials.step(run_id)
            self.searches.advance_all()
            self.last_tick = time.time()
        except Exception as exc:  # the database is unreachable, Ray is down...: try again
            self.last_error = f"{type(exc).__name__}: {exc}"
            log.exception("scheduler tick failed")

    def _refresh_ray_info(self) -> None:
        now = time.monotonic()
        if now - self._ray_info_at >= RAY_INFO_EVERY_S:
            self._ray_info_at = now
            self.ray_info = self.backend.describe()
            self.trials.resources = self.backend.cluster_resources()
