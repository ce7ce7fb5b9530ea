"""Measuring the rates: child processes (`python -m condt.throughput`) that run the real trainer
for a few steps of each kind on a stand-in dataset of its shapes and print one JSON line per
kind, stored in the rate book as it arrives.

The kinds are timed by as many children as the machine has slots for their threads (two
children of one thread on two cores): the kinds finish sooner, and each is timed sharing the
cores as a sweep's trials share them, at the trials' niceness (`Settings.ray_worker_niceness`).
The first kind of each group (`condt.throughput.rate_group`) is timed first (`measure_order`), so
that every other kind of the group can be priced provisionally from it by FLOPs until its own
rates arrive; a group slow to time is first timed on a quick probe (`quick_probes`)."""

from __future__ import annotations

import functools
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from condt.settings import child_environment
from service.core.config import get_settings
from service.estimate.rates import RateBook, rates_file
from service.estimate.runs import Kind

MEASURE_TIMEOUT_S = 300.0  # per kind: a child is stopped after this times its number of kinds
KIND_PRIOR_S = 40.0  # a kind's measurement, before one of its group has been timed (time left)
# a group whose cheapest kind's main step is above this many FLOPs (an Atari step: 2.5e11) is
# first timed on a quick probe: that kind at a 16th of its batch, 20-step evaluation episodes and
# no t-SNE export, a source for the group's provisional prices within seconds
QUICK_PROBE_FLOPS = 2e10
QUICK_PROBE_SHRINK = 16
QUICK_SUFFIX = "|quick-probe"


def _lower_priority(niceness: int) -> None:  # in the measurement child, before it runs
    os.nice(max(niceness - os.nice(0), 0))


class Measurer:
    """The measurements of one rate book (`book`): the kinds being measured, each child's kinds
    not timed yet, and the kinds whose measurement failed (`errors`, by key)."""

    def __init__(self, book: RateBook) -> None:
        self.book = book
        self._lock = threading.Lock()
        self._one_at_a_time = threading.Lock()
        self._pending: set[str] = set()
        # the measurement in progress: each child's kinds not yet timed, and when it began one
        self._queues: list[list[tuple[str, str]]] = []  # [(key, group)] per child
        self._began: list[float] = []
        self._procs: set[subprocess.Popen] = set()
        self._quick: set[str] = set()  # the keys the children print for the quick probes
        self.errors: dict[str, str] = {}

    def pending(self, keys: set[str]) -> bool:
        with self._lock:
            return bool(keys & self._pending)

    def seconds_left(self) -> float | None:
        """Expected seconds until the measurement in progress has timed every kind: per child,
        its kinds left at the mean time a kind of their group took (KIND_PRIOR_S before one
        did), less what its current kind has run; the slowest child's."""
        took: dict[str, list[float]] = {}
        for key, entry in self.book.entries().items():
            if "group" in entry and "seconds" in entry and not key.endswith(QUICK_SUFFIX):
                took.setdefault(entry["group"], []).append(float(entry["seconds"]))
        with self._lock:
            queues, began = [list(q) for q in self._queues], list(self._began)
        if not any(queues):
            return None
        left = []
        for queue, start in zip(queues, began, strict=True):
            each = [sum(took[g]) / len(took[g]) if took.get(g) else KIND_PRIOR_S for _, g in queue]
            left.append(max(sum(each) - (time.monotonic() - start if each else 0.0), 0.0))
        return round(max(left), 1)

    def busy(self) -> bool:
        """A measurement of any kind is running now (its children share the cores)."""
        with self._lock:
            return bool(self._pending or self._procs or any(self._queues))

    def stop(self) -> None:
        """End the measurement children running now (their kinds are measured again next time)."""
        with self._lock:
            procs = list(self._procs)
        for proc in procs:
            proc.kill()

    def measure(self, kinds: list[Kind]) -> None:
        """Start measuring the `kinds` that are neither being measured nor failed; returns at once."""
        with self._lock:
            todo = [k for k in kinds if k.key not in self._pending and k.key not in self.errors]
            self._pending |= {k.key for k in todo}
        if todo:
            threading.Thread(target=self._measure, args=(todo,), daemon=True,
                             name="condt-measure-rates").start()

    def _measure(self, todo: list[Kind]) -> None:
        by_threads: dict[int, list[Kind]] = {}
        for kind in todo:
            by_threads.setdefault(kind.threads, []).append(kind)
        try:
            # one measurement at a time: two would slow each other and store wrong rates
            with self._one_at_a_time:
                for threads, kinds in by_threads.items():
                    self._measure_threads(threads, kinds)
        finally:
            with self._lock:
                self._pending -= {k.key for k in todo}
                self._queues, self._began = [], []

    def _measure_threads(self, threads: int, kinds: list[Kind]) -> None:
        """Time `kinds` (of `threads` threads each), their groups' quick probes first, dealt in
        turn to as many children as the cores hold; returns when every child has ended."""
        children = max(1, min((os.cpu_count() or 1) // threads, len(kinds)))
        ordered = measure_order(kinds)
        quick = quick_probes(ordered)
        ordered = quick + ordered
        shares = [ordered[i::children] for i in range(children)]
        with self._lock:
            self._quick |= {k.key for k in quick}
            self._queues = [[(k.key, k.group) for k in share] for share in shares]
            self._began = [time.monotonic()] * children
        workers = [threading.Thread(target=self._run_child, args=(threads, share, i), daemon=True,
                                    name=f"condt-measure-rates-{i}") for i, share in enumerate(shares)]
        for w in workers:
            w.start()
        for w in workers:
            w.join()

    def _run_child(self, threads: int, kinds: list[Kind], child: int = 0) -> None:
        """One child process times `kinds` in turn; each kind's rates are stored as soon as its
        line arrives, so a dry run meanwhile prices what is measured and says how far it is."""
        seen: set[str] = set()
        timed_out = threading.Event()
        niceness = get_settings().ray_worker_niceness
        with tempfile.TemporaryDirectory(prefix="condt-rates-") as tmp:
            files = []
            for i, kind in enumerate(kinds):
                path = Path(tmp) / f"{i}.json"
                path.write_text(kind.config.model_dump_json())
                files.append(str(path))
            env = child_environment(OMP_NUM_THREADS=str(threads))
            with open(Path(tmp) / "stderr.txt", "w+") as stderr:
                proc = subprocess.Popen(
                    [sys.executable, "-m", "condt.throughput", "--threads", str(threads), *files],
                    stdout=subprocess.PIPE, stderr=stderr, text=True, env=env,
                    preexec_fn=functools.partial(_lower_priority, niceness) if hasattr(os, "nice") else None)
                with self._lock:
                    self._procs.add(proc)
                timer = threading.Timer(MEASURE_TIMEOUT_S * len(kinds),
                                        lambda: (timed_out.set(), proc.kill()))
                timer.start()
                try:
                    for line in proc.stdout:
                        self._take(line, seen, child)
                    proc.wait()
                finally:
                    timer.cancel()
                    with self._lock:
                        self._procs.discard(proc)
                stderr.seek(0)
                problem = stderr.read().strip()[-300:]
        for kind in kinds:
            if kind.key not in seen:
                self.errors[kind.key] = (
                    f"measuring took over {MEASURE_TIMEOUT_S:.0f} s a kind" if timed_out.is_set()
                    else f"the measurement exited with code {proc.returncode}: {problem}")

    def _take(self, line: str, seen: set[str], child: int = 0) -> None:
        """One line of the child's: a kind's rates (stored, with its group, FLOPs and the
        measurement's seconds) or its error."""
        try:
            row = json.loads(line)
        except ValueError:
            return
        key = row.get("key", "?")
        seen.add(key)
        if "rates" in row:
            with self._lock:
                stored = key + QUICK_SUFFIX if key in self._quick else key
            self.book.store(stored, {**row["rates"], **{k: row[k] for k in ("group", "flops", "seconds",
                                                                           "problems") if k in row}})
        else:
            self.errors[key] = row.get("error", "unknown error")
        with self._lock:
            if child < len(self._queues):
                self._queues[child] = [(k, g) for k, g in self._queues[child] if k != key]
                self._began[child] = time.monotonic()


def quick_probes(ordered: list[Kind]) -> list[Kind]:
    """A quick probe (QUICK_PROBE_FLOPS) for each group of `ordered` whose first kind is slow to
    time: its config at a QUICK_PROBE_SHRINK-th of the batch, short evaluation episodes and no
    export. Stored under its key + QUICK_SUFFIX, it is a source for provisional prices (by
    FLOPs, as any measured kind), never a kind's own rates."""
    probes, groups, keys = [], set(), {k.key for k in ordered}
    for kind in ordered:
        if kind.group in groups:
            continue
        groups.add(kind.group)
        if kind.flops["main"] > QUICK_PROBE_FLOPS:
            quick = Kind.of(kind.config.with_overrides({
                "train.batch_size": max(2, kind.config.train.batch_size // QUICK_PROBE_SHRINK),
                "eval.max_steps": 20, "eval.export_embeddings": False}), kind.threads, kind.spec)
            if quick.key not in keys:  # a kind of the sweep already
                probes.append(quick)
    return probes


def measure_order(kinds: list[Kind]) -> list[Kind]:
    """The order the kinds are timed in (dealt to the children in turn): first, in each group,
    its cheapest kind (the first to answer) and its cheapest pre-training kind (so that the
    group's pre-training is priced from a measured one), then the rest, cheapest first."""
    by_group: dict[str, list[Kind]] = {}
    for kind in sorted(kinds, key=lambda k: (k.flops["main"], k.key)):
        by_group.setdefault(kind.group, []).append(kind)
    first, second, rest = [], [], []
    for group in by_group.values():
        first.append(group[0])
        pre = [k for k in group[1:] if k.config.train.pretrain_steps]
        chosen = pre[0] if pre and not group[0].config.train.pretrain_steps else None
        if chosen is not None:
            second.append(chosen)
        rest += [k for k in group[1:] if k is not chosen]
    return first + second + sorted(rest, key=lambda k: k.flops["main"])


_measurer: Measurer | None = None


def measurer() -> Measurer:
    """The measurements of the service's rate book (`rates_file`): one while that file stays."""
    global _measurer
    path = rates_file()
    if _measurer is None or _measurer.book.path != path:
        _measurer = Measurer(RateBook(path))
    return _measurer


def rate_book() -> RateBook:
    """The service's rate book (`measurer`'s)."""
    return measurer().book
