"""What a sweep will cost before it is submitted: `POST /api/sweeps?dry_run=true` and the form's
"Estimate cost".

Every run is planned and resolved as at submission (`service.plan`, in the same order), priced
with this machine's measured rates (`condt.throughput`: seconds per pre-training step, main step,
evaluation step, probe, and the load) and laid out on the cluster's parallel slots in submission
order, as the scheduler starts them. Rates are measured once per kind of run and machine, by a
child process that runs the real trainer for a few steps, and kept in
``$CONDT_HOME/step_rates.json``; a dry run that needs a kind not measured yet starts the
measurement and answers ``measuring: true`` with the counts only. The estimate is for the sweep
alone on an idle cluster; runs already queued say how many wait ahead of it. On this 2-core
machine it came out low by a quarter (docs/reproduction.md): the trials of a sweep stepped
1.2-1.7x slower than the same steps timed alone or two at a time, the difference being the
controller, Ray's own processes and the client sharing the cores.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from condt.config import RunConfig
from condt.data.registry import DatasetFacts
from condt.experiment import resolve_config
from condt.paths import condt_home
from condt.throughput import Rates, machine_id, predict, rate_key
from service.api.schemas.requests import SweepCreate
from service.core.config import get_settings
from service.models import ACTIVE_STATUSES, Run
from service.plan import PlannedRun, dataset_facts_or_problem, plan_runs
from service.search.searchers import expand
from service.transitions import needs

log = logging.getLogger(__name__)
# a trial's own start on top of the measured load: the Ray actor's process and imports, and its
# MLflow run: 10-14 s per run here (a run's wall time less its trainer's time and load, on the
# demo's runs; docs/reproduction.md)
ACTOR_START_S = 12.0
MEASURE_TIMEOUT_S = 600.0


class RateBook:
    """The measured rates of this machine, on disk, and the one measurement in progress."""

    def __init__(self, path: Path | None = None) -> None:
        self.path = path or condt_home() / "step_rates.json"
        self._lock = threading.Lock()
        self._one_at_a_time = threading.Lock()
        self._pending: set[str] = set()
        self.errors: dict[str, str] = {}

    def _read(self) -> dict[str, Any]:
        try:
            return json.loads(self.path.read_text())
        except (FileNotFoundError, ValueError):
            return {}

    def get(self, key: str) -> Rates | None:
        entry = self._read().get(machine_id(), {}).get(key)
        try:
            return None if entry is None else Rates.from_json(entry)
        except (KeyError, TypeError):
            return None  # written by an older version: measured again

    def _store(self, key: str, rates: dict[str, Any]) -> None:
        with self._lock:
            data = self._read()
            data.setdefault(machine_id(), {})[key] = rates
            tmp = self.path.with_suffix(".tmp")
            self.path.parent.mkdir(parents=True, exist_ok=True)
            tmp.write_text(json.dumps(data, indent=1, sort_keys=True))
            tmp.replace(self.path)

    def pending(self, keys: set[str]) -> bool:
        with self._lock:
            return bool(keys & self._pending)

    def measure(self, configs: dict[str, tuple[RunConfig, int]]) -> None:
        """Start measuring the kinds in `configs` ({key: (resolved config, threads)}) that are
        neither stored nor being measured; returns at once."""
        with self._lock:
            todo = {k: v for k, v in configs.items() if k not in self._pending and k not in self.errors}
            self._pending |= set(todo)
        if todo:
            threading.Thread(target=self._measure, args=(todo,), daemon=True,
                             name="condt-measure-rates").start()

    def _measure(self, todo: dict[str, tuple[RunConfig, int]]) -> None:
        by_threads: dict[int, list[tuple[str, RunConfig]]] = {}
        for key, (cfg, threads) in todo.items():
            by_threads.setdefault(threads, []).append((key, cfg))
        try:
            # one measurement at a time: two would slow each other and store wrong rates
            with self._one_at_a_time:
                for threads, items in by_threads.items():
                    self._run_child(threads, sorted(items, key=lambda kv: kv[1].dataset))
        finally:
            with self._lock:
                self._pending -= set(todo)

    def _run_child(self, threads: int, items: list[tuple[str, RunConfig]]) -> None:
        """One child process times `items` in turn; each kind's rates are stored as soon as its
        line arrives, so a dry run meanwhile prices what is measured and says how far it is."""
        seen: set[str] = set()
        timed_out = threading.Event()
        with tempfile.TemporaryDirectory(prefix="condt-rates-") as tmp:
            files = []
            for i, (_, cfg) in enumerate(items):
                path = Path(tmp) / f"{i}.json"
                path.write_text(cfg.model_dump_json())
                files.append(str(path))
            env = dict(os.environ, OMP_NUM_THREADS=str(threads))
            with open(Path(tmp) / "stderr.txt", "w+") as stderr:
                proc = subprocess.Popen(
                    [sys.executable, "-m", "condt.throughput", "--threads", str(threads), *files],
                    stdout=subprocess.PIPE, stderr=stderr, text=True, env=env)
                timer = threading.Timer(MEASURE_TIMEOUT_S, lambda: (timed_out.set(), proc.kill()))
                timer.start()
                try:
                    for line in proc.stdout:
                        self._take(line, seen)
                    proc.wait()
                finally:
                    timer.cancel()
                stderr.seek(0)
                problem = stderr.read().strip()[-300:]
        for key, _ in items:
            if key not in seen:
                self.errors[key] = (f"measuring took over {MEASURE_TIMEOUT_S:.0f} s" if timed_out.is_set()
                                    else f"the measurement exited with code {proc.returncode}: {problem}")

    def _take(self, line: str, seen: set[str]) -> None:
        """One line of the child's: a kind's rates (stored) or its error."""
        try:
            row = json.loads(line)
        except ValueError:
            return
        seen.add(row.get("key"))
        if "rates" in row:
            self._store(row["key"], row["rates"])
        else:
            self.errors[row.get("key", "?")] = row.get("error", "unknown error")


_book: RateBook | None = None


def rate_book() -> RateBook:
    global _book
    if _book is None or _book.path != condt_home() / "step_rates.json":
        _book = RateBook()
    return _book


def assumed_facts(dataset: str) -> DatasetFacts:
    """A missing dataset's facts as its full-size version would have them (D4RL's and DT's sizes,
    full-length episodes): enough to price its runs."""
    from condt.data.catalog import get_spec
    from condt.data.generators import default_transitions

    spec = get_spec(dataset)
    n = default_transitions(spec)
    return DatasetFacts(dataset, n, spec.max_ep_len, "not on this machine", max(n // spec.max_ep_len, 1))


@dataclass
class _Planned:
    config: RunConfig
    facts: DatasetFacts
    threads: int
    key: str
    runnable: bool


def _slots(cluster: dict[str, Any] | None, threads: int) -> tuple[int, str | None]:
    """Parallel runs the cluster holds, and a note where it had to be guessed."""
    cpus = ((cluster or {}).get("resources") or {}).get("CPU")
    if cpus:
        return max(int(cpus // max(threads, 1)), 1), None
    settings = get_settings()
    if settings.ray_address is None:  # the embedded Ray: all CPUs unless limited
        cpus = settings.ray_num_cpus or os.cpu_count() or 1
        return max(int(cpus // max(threads, 1)), 1), None
    return 1, "the Ray cluster's CPUs are not known yet (it is not connected): assumed 1 slot"


def _makespan(durations: list[float], slots: int) -> float:
    """Runs start in order whenever a slot frees up (the scheduler submits in run order)."""
    free = [0.0] * slots
    for d in durations:
        i = min(range(slots), key=free.__getitem__)
        free[i] += d
    return max(free) if durations else 0.0


def _priced_configurations(payload: SweepCreate, problems: list[str]) -> list[dict[str, Any] | None]:
    """The configurations a search will run (grid, random: exactly those; Optuna: as many random
    samples of the same space, since it picks as results come in)."""
    if payload.search is None:
        return [None]
    search = payload.search.model_dump()
    if search["algorithm"] == "optuna":
        problems.append("Optuna chooses its configurations as results come in: they are priced as "
                        "random samples of the same space")
        search["algorithm"] = "random"
    if search.get("early_stop"):
        problems.append("early stopping ends some runs sooner: the estimate runs every run to the end "
                        "(an upper bound)")
    return expand(search)


def priced_plan(payload: SweepCreate, problems: list[str]) -> list[PlannedRun]:
    """The runs the estimate prices: the submission's plan (`plan_runs`), in its order, with an
    Optuna search's configurations priced as random ones."""
    return plan_runs(payload, _priced_configurations(payload, problems))


def _facts_for(dataset: str, known: dict[str, tuple[DatasetFacts, bool]],
               problems: list[str]) -> tuple[DatasetFacts, bool]:
    """The dataset's facts and whether it is here (else its full-size version's, with a problem)."""
    if dataset not in known:
        facts = dataset_facts_or_problem(dataset)
        if isinstance(facts, str):
            problems.append(f"{dataset} is not on this machine (`condt data info {dataset}` says how to "
                            "get it): its runs would fail at once; they are priced as if its "
                            "full-size dataset were here")
            known[dataset] = (assumed_facts(dataset), False)
        else:
            known[dataset] = (facts, True)
    return known[dataset]


def _resolved(payload: SweepCreate, problems: list[str], cpus_per_run: int) -> list[_Planned]:
    """The priced plan's runs resolved with their datasets' facts, as at submission."""
    known: dict[str, tuple[DatasetFacts, bool]] = {}
    planned = []
    for run in priced_plan(payload, problems):
        facts, runnable = _facts_for(run.dataset, known, problems)
        cfg = resolve_config(run.config, facts)
        threads = needs(cfg, cpus_per_run)[0]
        planned.append(_Planned(cfg, facts, threads, rate_key(cfg, threads), runnable))
    return planned


def _rates(planned: list[_Planned], problems: list[str],
           measure: bool = True) -> tuple[dict[str, Rates | None], bool, bool]:
    """Each kind's stored rates; whether some are missing, and whether they are being measured
    (with `measure`, the missing ones are measured now, on data that is here where it can be)."""
    book = rate_book()
    rates = {p.key: book.get(p.key) for p in planned}
    missing: dict[str, tuple[RunConfig, int]] = {}
    for p in sorted(planned, key=lambda p: not p.runnable):  # time a kind on data that is here
        if rates[p.key] is None and p.key not in missing:
            missing[p.key] = (p.config, p.threads)
    failed = {k: book.errors[k] for k in missing if k in book.errors}
    if missing and measure:
        book.measure(missing)
    measuring = book.pending(set(missing))
    for key, error in failed.items():
        problems.append(f"the step rate of {key.split('|')[0]}/{key.split('|')[1]} could not be "
                        f"measured: {error}")
    return rates, bool(missing), measuring or (bool(missing) and not failed)


def _seconds(p: _Planned, r: Rates) -> tuple[float, dict[str, Any]]:
    """The run's predicted wall time, and its row of the estimate's `per_run`."""
    parts = predict(p.config, r, p.facts.num_transitions, p.facts.mean_episode_length)
    seconds = parts["total"] + ACTOR_START_S
    return seconds, {"variant": p.config.variant, "dataset": p.config.dataset, "seed": p.config.seed,
                     "total_steps": p.config.train.total_steps, "seconds": round(seconds, 1),
                     "parts": {k: round(v, 3) for k, v in parts.items() if k != "total"}}


def estimate_sweep(session: Session, payload: SweepCreate,
                   cluster: dict[str, Any] | None = None, *, measure: bool = True) -> dict[str, Any]:
    """Runs, steps, evaluation episodes and the estimated wall time of `payload` on this cluster
    (`cluster`: the scheduler's Ray description, with its resources). `measure=False` prices
    from the rates already stored and starts no measurement (one would compete with trials)."""
    cpus_per_run = get_settings().cpus_per_run
    problems: list[str] = []
    planned = _resolved(payload, problems, cpus_per_run)
    rates, missing, measuring = _rates(planned, problems, measure)
    slots, note = _slots(cluster, max((p.threads for p in planned), default=cpus_per_run))
    if note:
        problems.append(note)
    priced = [_seconds(p, r) for p in planned if (r := rates[p.key]) is not None]
    durations = [seconds for seconds, _ in priced]
    per_run = [row for _, row in priced]
    known = not missing and bool(planned)
    ahead = session.scalar(select(func.count()).select_from(Run).where(Run.status.in_(ACTIVE_STATUSES)))
    cpu_seconds = sum(d * p.threads for d, p in zip(durations, planned, strict=True)) if known else 0.0
    return {
        "runs": len(planned), "runnable": sum(p.runnable for p in planned),
        "total_steps": sum(p.config.train.total_steps for p in planned),
        "eval_episodes": sum((p.config.eval.episodes or 0) * len(p.config.evaluation_steps())
                             for p in planned),
        "slots": slots, "measuring": measuring,
        "kinds": len(rates), "kinds_measured": sum(r is not None for r in rates.values()),
        "wall_seconds": round(_makespan(durations, slots), 1) if known else None,
        "cpu_hours": round(cpu_seconds / 3600, 2) if known else None,
        "queued_ahead": int(ahead or 0), "machine": machine_id(), "per_run": per_run,
        "problems": problems,
    }
