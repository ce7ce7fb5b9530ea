"""The scheduler's searches: each tick, an Optuna search whose runs changed is told what ended and
makes new configurations; each new result of a search run is given to ASHA once
(`service.search.runs` does the work on the rows)."""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

from sqlalchemy import select
from sqlalchemy.orm import object_session

from condt.records import TrialState
from service.db import Database
from service.models import Run, Sweep
from service.search.runs import advance, early_stop, needs_advance, search_finished, stop_configuration
from service.sweeps import is_imported

log = logging.getLogger("condt.service.scheduler")


class SearchDriver:
    """What the scheduler remembers of its searches between ticks: the metric step each run was
    last judged at (ASHA), the run statuses each Optuna search was last advanced on, and the
    searches with nothing more to do."""

    def __init__(self, db: Database, report: Callable[[str], None], stop: threading.Event) -> None:
        self.db = db
        self.report = report  # told what went wrong (the scheduler's last error)
        self.stop = stop
        self._judged: dict[int, int] = {}
        self._search_seen: dict[int, tuple] = {}
        self._searches_done: set[int] = set()

    def advance_all(self) -> None:
        """Optuna searches whose runs changed: tell the searcher what ended, make new configurations
        (their runs are submitted by the next tick). Imported searches are read-only: never."""
        with self.db.session() as s:
            ids = s.scalars(select(Sweep.id).where(Sweep.search.is_not(None), ~is_imported(Sweep.id))).all()
        for sweep_id in ids:
            if sweep_id in self._searches_done or self.stop.is_set():
                continue
            self._advance(sweep_id)

    def _advance(self, sweep_id: int) -> None:
        with self.db.session() as s:
            sweep = s.get(Sweep, sweep_id)
            if sweep is None or not needs_advance(sweep):
                self._searches_done.add(sweep_id)
                return
            seen = tuple((r.id, r.status) for r in sweep.runs)
            if self._search_seen.get(sweep_id) == seen:
                return
            try:
                new = advance(s, sweep)
                s.commit()
            except Exception as exc:
                s.rollback()
                self.report(f"search of sweep {sweep_id}: {type(exc).__name__}: {exc}")
                log.exception("sweep %s: the search could not advance", sweep_id)
                return
            if new:
                log.info("sweep %s: the searcher made %d runs (configuration %s)", sweep_id,
                         len(new), new[0].config_index)
            self._search_seen[sweep_id] = tuple((r.id, r.status) for r in sweep.runs)
            if search_finished(sweep):
                self._searches_done.add(sweep_id)

    def judge(self, run: Run, state: TrialState) -> None:
        """ASHA's verdict on a search run's newest result, once per new metric step: if it stops
        the run, it and the other seeds of its configuration are stopped (in the run's session,
        not committed; the next tick stops their actors: a checkpoint, then the end)."""
        if run.config_index is None or not state.metric_steps:
            return
        newest = max(state.metric_steps.values())
        if self._judged.get(run.id) == newest:
            return
        self._judged[run.id] = newest
        stop = early_stop(run, state.metrics, state.metric_steps)
        if stop is not None:
            stopped = stop_configuration(object_session(run), run, stop)
            log.info("runs %s: %s", ", ".join(str(r.id) for r in stopped), stop.reason)

    def rolled_back(self, run_id: int) -> None:
        """The run's step was rolled back: so was any early-stopping decision on it."""
        self._judged.pop(run_id, None)
