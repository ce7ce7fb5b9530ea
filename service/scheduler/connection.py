"""The scheduler's connection to Ray and to the MLflow store: each tried until it answers, with
one retry helper, and what to report meanwhile."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

from condt.tracking import ensure_store, tracking_uri
from worker import EmbeddedRayFailed, EmbeddedRayTimeout, RayBackend

log = logging.getLogger("condt.service.scheduler")
RETRY_EVERY_S = 5.0
SLOW_CONNECT_S = 15.0  # a cluster that has not answered by then is reported on every page
CLUSTER_HINT = ("Check that it runs and that RAY_ADDRESS (and its auth token) are right, or unset "
                "RAY_ADDRESS to start an embedded Ray")


def retry(attempt: Callable[[], object], problem: Callable[[Exception], str], report: Callable[[str], None],
          stop: threading.Event, every_s: float | None = None,
          fatal: tuple[type[Exception], ...] = ()) -> bool:
    """Call `attempt` until it returns, waiting `every_s` (default RETRY_EVERY_S) after each
    failure, which is reported as `problem(exc)`. False when `stop` is set first; an exception in
    `fatal` (retrying would fail the same way) is raised."""
    every_s = RETRY_EVERY_S if every_s is None else every_s
    while not stop.is_set():
        try:
            attempt()
            return True
        except fatal:
            raise
        except Exception as exc:
            report(problem(exc))
            stop.wait(every_s)
    return False


def ray_problem(address: str | None) -> Callable[[Exception], str]:
    def problem(exc: Exception) -> str:
        if isinstance(exc, EmbeddedRayTimeout):  # a busy machine: it will start when it can
            return f"{exc}; trying again every {RETRY_EVERY_S:.0f} s"
        return (f"cannot reach the Ray cluster at {address} ({type(exc).__name__}: {exc}); "
                f"retrying every {RETRY_EVERY_S:.0f} s. {CLUSTER_HINT}")
    return problem


def mlflow_problem(exc: Exception) -> str:
    return (f"cannot open the MLflow store {tracking_uri()} ({type(exc).__name__}: {exc}); "
            f"retrying every {RETRY_EVERY_S:.0f} s")


class _Either:
    """Set when either of two events is (what `retry` reads of its `stop`)."""

    def __init__(self, a: threading.Event, b: threading.Event) -> None:
        self.a, self.b = a, b

    def is_set(self) -> bool:
        return self.a.is_set() or self.b.is_set()

    def wait(self, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while not self.is_set() and (left := deadline - time.monotonic()) > 0:
            self.a.wait(min(left, 0.1))
        return self.is_set()


def connect(backend: RayBackend, report: Callable[[str], None], stop: threading.Event) -> bool:
    """Connect to Ray and open the MLflow store side by side (the store's opening, MLflow's
    import and its schema check, takes 2-3 s that Ray's start would otherwise be followed by),
    each retried until it answers; False if `stop` is set first. Raises `EmbeddedRayFailed` when
    the embedded Ray cannot start at all (the store's opening is stopped then)."""
    given_up = threading.Event()
    opened: list[bool] = []
    store = threading.Thread(target=lambda: opened.append(
        retry(ensure_store, mlflow_problem, report, _Either(stop, given_up))),
        name="condt-mlflow-store", daemon=True)
    store.start()
    try:
        ray_ok = retry(backend.connect, ray_problem(backend.address), report, stop,
                       fatal=(EmbeddedRayFailed,))
    except BaseException:
        given_up.set()  # no report of the store's after the scheduler's failure
        store.join(10)
        raise
    if not ray_ok:
        given_up.set()
    store.join()
    return ray_ok and bool(opened) and opened[0]


def slow_connect_problem(address: str | None, since: float | None) -> str | None:
    """What to report while the connection to a cluster has not answered for SLOW_CONNECT_S
    (ray.init may hang for minutes before it raises)."""
    if not address:
        return None
    waited = time.monotonic() - (since or time.monotonic())
    if waited <= SLOW_CONNECT_S:
        return None
    return f"still connecting to the Ray cluster at {address} after {waited:.0f} s. {CLUSTER_HINT}"
