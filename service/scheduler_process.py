"""The scheduler in a process of its own, beside the API: how `condt serve` runs it.

Why a process: the scheduler is Ray's driver. Sharing a process with the API, it stalled the
API's event loop for hundreds of milliseconds at a time, whatever the trials' CPU priority: with
200 clients polling a sweep while it trained, p99 was 123–1780 ms in one process and 9–20 ms
with the same scheduler in another (`benchmarks/service_load.py --busy`; docs/performance.md).

The child (`python -m service.scheduler_process`) builds the same `Scheduler` from the same
settings (the environment), publishes its status to the database every second (the meta row
``scheduler_status``: the API answers /api/health and the dashboard's banner from it), stops on
SIGINT or SIGTERM (the parent sends SIGINT: Ray's crash handler reports a SIGTERM with a stack
dump), and ends with its parent even when the parent is SIGKILLed (PR_SET_PDEATHSIG),
so a restarted controller never meets an orphaned scheduler. It exits 1 when it cannot run at
all (the embedded Ray did not start), and `SchedulerProcess` in the parent hands that message on.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

from service.db import Database
from service.models import Meta
from service.scheduler import Scheduler, problem_of

STATUS_KEY = "scheduler_status"
PUBLISH_EVERY_S = 1.0
STALE_AFTER_S = 30.0  # a status older than this means the scheduler process is stuck
log = logging.getLogger("condt.service.scheduler")


def publish(db: Database, status: dict[str, Any]) -> None:
    with db.session() as s:
        s.merge(Meta(key=STATUS_KEY, value=json.dumps({**status, "pid": os.getpid(),
                                                        "published_at": time.time()})))
        s.commit()


def read_status(db: Database) -> dict[str, Any] | None:
    with db.session() as s:
        row = s.get(Meta, STATUS_KEY)
        return None if row is None else json.loads(row.value)


class SchedulerProcess:
    """The parent's handle on the scheduler process, with the in-process `Scheduler`'s verbs:
    start, stop, status, problem. `on_fatal(message)` is called (from a watcher thread) when the
    process ends by itself."""

    def __init__(self, db: Database, on_fatal: Callable[[str], None] | None = None,
                 log_level: str = "info") -> None:
        self.db = db
        self.on_fatal = on_fatal
        self.log_level = log_level
        self.proc: subprocess.Popen | None = None
        self._stopping = False

    def start(self) -> None:
        publish(self.db, {"state": "starting", "last_error": None})  # not a dead one's last words
        # a session of its own: a Ctrl-C in the terminal reaches the API, which then stops it
        self.proc = subprocess.Popen([sys.executable, "-m", "service.scheduler_process",
                                      "--log-level", self.log_level, "--parent-pid", str(os.getpid())],
                                     start_new_session=True)
        threading.Thread(target=self._watch, name="condt-scheduler-watch", daemon=True).start()

    def _watch(self) -> None:
        code = self.proc.wait()
        if self._stopping:
            return
        status = read_status(self.db) or {}
        message = status.get("last_error") or f"the scheduler process exited with code {code}"
        log.error("the scheduler process ended: %s", message)
        if self.on_fatal is not None:
            self.on_fatal(message)

    def stop(self, timeout: float = 30.0) -> None:
        self._stopping = True
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.send_signal(signal.SIGINT)  # it stops its loop and shuts its Ray down
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()

    def status(self) -> dict[str, Any]:
        status = read_status(self.db) or {"state": "starting"}
        age = time.time() - status.pop("published_at", time.time())
        if self.proc is not None and self.proc.poll() is not None and status.get("state") != "failed":
            status["state"] = "stopped"
        elif status.get("state") not in ("failed", "stopped") and age > STALE_AFTER_S:
            status |= {"state": "error", "last_error": f"the scheduler process (pid {status.get('pid')}) "
                       f"has not reported for {age:.0f} s"}
        status["process"] = {"pid": status.pop("pid", None), "status_age_s": round(age, 2)}
        return status

    def problem(self) -> str | None:
        return problem_of(self.status())


def _die_with_parent() -> None:
    """Linux: SIGINT when the parent dies, however it dies. Elsewhere the loop checks getppid."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGINT)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def lower_autogroup(nice: int | None) -> str | None:
    """Give this process's autogroup (its session: the scheduler, Ray's services and the trials it
    starts, since Ray forks them with `setpgrp`, not `setsid`) the weight of one process at `nice`.

    With `kernel.sched_autogroup_enabled = 1`, the default of many distribution kernels, the CPU
    is shared between sessions first and by niceness only inside each: the trials' nice 15 then
    counts for nothing against the API's session, and two trials take half the CPU from it.
    Returns what the kernel reads back (e.g. "/autogroup-12 nice 19"), or None where there are no
    autogroups (another OS, a kernel without them); writing while they are switched off is kept
    for when they are switched on, and costs nothing."""
    path = "/proc/self/autogroup"
    if nice is None or not os.path.exists(path):
        return None
    try:
        with open(path, "w") as f:
            f.write(str(nice))
        with open(path) as f:
            return f.read().strip()
    except OSError as exc:  # a value below 0 needs CAP_SYS_NICE: leave it as it is
        log.warning("could not set the scheduler's autogroup to nice %s: %s", nice, exc)
        return None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m service.scheduler_process")
    parser.add_argument("--log-level", default="info")
    parser.add_argument("--parent-pid", type=int, default=0, help="end when this process has ended")
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    parent = args.parent_pid
    _die_with_parent()
    from service.core.config import get_settings

    settings = get_settings()
    group = lower_autogroup(settings.scheduler_autogroup_nice)
    if group:
        log.info("scheduler process %d: %s", os.getpid(), group)
    db = Database(settings.resolved_database_url())
    done = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: done.set())
    scheduler = Scheduler(db, settings, on_fatal=lambda _message: done.set())
    scheduler.start()  # its own thread starts Ray and shuts it down (both in that thread)
    from service.search.tune import warm_up

    warm_up()  # Ray Tune's imports, before a search's first early-stopping decision needs them
    while not done.wait(PUBLISH_EVERY_S):
        if parent and os.getppid() != parent:  # the parent is gone (no PDEATHSIG here)
            break
        try:
            publish(db, scheduler.status())
        except Exception:  # the database is briefly unavailable: the next second tries again
            log.exception("could not publish the scheduler's status")
    scheduler.stop()
    publish(db, scheduler.status())
    db.dispose()
    return 1 if scheduler.state == "failed" else 0


if __name__ == "__main__":
    sys.exit(main())
