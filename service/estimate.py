"""What a sweep will cost before it is submitted: `POST /api/sweeps?dry_run=true` and the form's
"Estimate cost".

Every run is planned and resolved as at submission (`service.plan`, in the same order), priced
with this machine's measured rates (`condt.throughput`: seconds per pre-training step, main step,
evaluation step, probe, and the load) and laid out on the cluster's parallel slots in submission
order, as the scheduler starts them. Rates are measured once per kind of run and machine, by
child processes that run the real trainer for a few steps on a stand-in dataset of the kind's
shapes, one child per slot (two children of one thread on two cores, so each kind is timed
sharing the cores as a sweep's trials share them), and kept in ``$CONDT_HOME/step_rates.json``.
While they measure, a kind not measured yet is priced provisionally from a measured kind of its
group scaled by FLOPs (`condt.throughput.scaled_rates`), and the answer says how far the
measuring is (`kinds_measured`, `kinds_provisional`, `measure_seconds_left`). Every run's price is
multiplied by the machine's calibration: the median, over its recent finished runs, of wall
seconds over predicted seconds, which carries what timing the kinds cannot see (the controller,
Ray's and MLflow's processes beside the trials). Runs already queued say how many wait ahead of
the sweep; its price is for the sweep alone.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from condt.config import RunConfig
from condt.data.registry import DatasetFacts
from condt.paths import condt_home
from condt.presets import resolve_config
from condt.throughput import Rates, machine_id, predict, rate_group, rate_key, scaled_rates, step_flops
from service.api.schemas.requests import SweepCreate
from service.core.config import get_settings
from service.db import INSTANCE_KEY
from service.models import ACTIVE_STATUSES, Meta, Run
from service.plan import PlannedRun, dataset_facts_or_problem, plan_runs
from service.search.searchers import expand
from service.transitions import needs

log = logging.getLogger(__name__)
# a trial's own start on top of the measured load: the Ray actor's process and imports, and its
# MLflow run: 10-14 s per run here (a run's wall time less its trainer's time and load, on the
# demo's runs; docs/reproduction.md)
ACTOR_START_S = 12.0
MEASURE_TIMEOUT_S = 300.0  # per kind: a child is stopped after this times its number of kinds
CALIBRATION_RUNS = 20  # the recent finished runs whose wall time over its prediction is applied
KIND_PRIOR_S = 40.0  # a kind's measurement, before one of its group has been timed (time left)
# a group whose cheapest kind's main step is above this many FLOPs (an Atari step: 2.5e11) is
# first timed on a quick probe: that kind at a 16th of its batch, 20-step evaluation episodes and
# no t-SNE export, a source for the group's provisional prices within seconds
QUICK_PROBE_FLOPS = 2e10
QUICK_PROBE_SHRINK = 16
QUICK_SUFFIX = "|quick-probe"


def trial_niceness() -> int:
    """The niceness Ray starts its workers, and so the trials, at (``RAY_worker_niceness``, 15 by
    default): the measurement runs at it too, so that on a machine shared with other work the
    kinds are timed with the share of the CPU the trials will get."""
    try:
        return int(os.environ.get("RAY_worker_niceness", "15"))
    except ValueError:
        return 15


def _lower_priority() -> None:  # in the measurement child, before it runs
    os.nice(max(trial_niceness() - os.nice(0), 0))


class RateBook:
    """The measured rates of this machine, on disk, and the measurements in progress.

    The kinds to measure are timed by as many child processes as the machine has slots for
    their threads (two children of one thread on two cores): the kinds finish sooner, and each
    is timed sharing the cores as a sweep's trials share them. The first kind of each group
    (`condt.throughput.rate_group`) is timed first, so that every other kind of the group can be
    priced provisionally from it by FLOPs until its own rates arrive."""

    def __init__(self, path: Path | None = None) -> None:
        self.path = path or condt_home() / "step_rates.json"
        self._lock = threading.Lock()
        self._one_at_a_time = threading.Lock()
        self._pending: set[str] = set()
        # the measurement in progress: each child's kinds not yet timed, and when it began one
        self._queues: list[list[tuple[str, str]]] = []  # [(key, group)] per child
        self._began: list[float] = []
        self._procs: set[subprocess.Popen] = set()
        self._quick: set[str] = set()  # the keys the children print for the quick probes
        self.errors: dict[str, str] = {}

    def _read(self) -> dict[str, Any]:
        try:
            return json.loads(self.path.read_text())
        except (FileNotFoundError, ValueError):
            return {}

    def entries(self) -> dict[str, dict[str, Any]]:
        """This machine's stored entries by key: the rates' fields, and, for kinds measured by
        this version, "group", "flops" and "seconds" (the measurement's wall time)."""
        return {k: v for k, v in self._read().get(machine_id(), {}).items() if not k.startswith("_")}

    def get(self, key: str) -> Rates | None:
        return _from_entry(self.entries().get(key))

    def _update(self, change) -> None:
        with self._lock:
            data = self._read()
            change(data.setdefault(machine_id(), {}))
            tmp = self.path.with_suffix(".tmp")
            self.path.parent.mkdir(parents=True, exist_ok=True)
            tmp.write_text(json.dumps(data, indent=1, sort_keys=True))
            tmp.replace(self.path)

    def _store(self, key: str, entry: dict[str, Any]) -> None:
        self._update(lambda machine: machine.__setitem__(key, entry))

    def calibration_ratios(self) -> dict[str, float]:
        """Finished runs' wall seconds over their predicted seconds, by run ("<instance>/<id>")."""
        return dict(self._read().get(machine_id(), {}).get("_calibration", {}))

    def set_calibration(self, instance: str, ratios: dict[str, float]) -> None:
        """Keep `ratios` as the service `instance`'s runs (its recent ones: the older are dropped);
        other services' runs on this machine stay."""
        def change(machine: dict[str, Any]) -> None:
            others = {k: v for k, v in machine.get("_calibration", {}).items()
                      if not k.startswith(instance + "/")}
            machine["_calibration"] = others | ratios
        self._update(change)

    def pending(self, keys: set[str]) -> bool:
        with self._lock:
            return bool(keys & self._pending)

    def seconds_left(self) -> float | None:
        """Expected seconds until the measurement in progress has timed every kind: per child,
        its kinds left at the mean time a kind of their group took (KIND_PRIOR_S before one
        did), less what its current kind has run; the slowest child's."""
        took: dict[str, list[float]] = {}
        for key, entry in self.entries().items():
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
                    children = max(1, min((os.cpu_count() or 1) // threads, len(items)))
                    ordered = measure_order(items, threads)
                    quick = quick_probes(ordered, threads)
                    with self._lock:
                        self._quick |= {k for k, _ in quick}
                    ordered = quick + ordered
                    shares = [ordered[i::children] for i in range(children)]
                    with self._lock:
                        self._queues = [[(k, rate_group(c, threads)) for k, c in share] for share in shares]
                        self._began = [time.monotonic()] * children
                    workers = [threading.Thread(target=self._run_child, args=(threads, share, i),
                                                daemon=True, name=f"condt-measure-rates-{i}")
                               for i, share in enumerate(shares)]
                    for w in workers:
                        w.start()
                    for w in workers:
                        w.join()
        finally:
            with self._lock:
                self._pending -= set(todo)
                self._queues, self._began = [], []

    def _run_child(self, threads: int, items: list[tuple[str, RunConfig]], child: int = 0) -> None:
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
                    stdout=subprocess.PIPE, stderr=stderr, text=True, env=env,
                    preexec_fn=_lower_priority if hasattr(os, "nice") else None)
                with self._lock:
                    self._procs.add(proc)
                timer = threading.Timer(MEASURE_TIMEOUT_S * len(items),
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
        for key, _ in items:
            if key not in seen:
                self.errors[key] = (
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
            self._store(stored, {**row["rates"], **{k: row[k] for k in ("group", "flops", "seconds",
                                                                       "problems") if k in row}})
        else:
            self.errors[key] = row.get("error", "unknown error")
        with self._lock:
            if child < len(self._queues):
                self._queues[child] = [(k, g) for k, g in self._queues[child] if k != key]
                self._began[child] = time.monotonic()


def quick_probes(ordered: list[tuple[str, RunConfig]], threads: int) -> list[tuple[str, RunConfig]]:
    """A quick probe (QUICK_PROBE_FLOPS) for each group of `ordered` whose first kind is slow to
    time: its config at a QUICK_PROBE_SHRINK-th of the batch, short evaluation episodes and no
    export; (the key its child prints, config). Stored under that key + QUICK_SUFFIX, it is a
    source for provisional prices (by FLOPs, as any measured kind), never a kind's own rates."""
    probes, groups, keys = [], set(), {k for k, _ in ordered}
    for _, cfg in ordered:
        group = rate_group(cfg, threads)
        if group in groups:
            continue
        groups.add(group)
        if step_flops(cfg)["main"] > QUICK_PROBE_FLOPS:
            quick = cfg.with_overrides({
                "train.batch_size": max(2, cfg.train.batch_size // QUICK_PROBE_SHRINK),
                "eval.max_steps": 20, "eval.export_embeddings": False})
            if rate_key(quick, threads) not in keys:  # a kind of the sweep already
                probes.append((rate_key(quick, threads), quick))
    return probes


def measure_order(items: list[tuple[str, RunConfig]], threads: int) -> list[tuple[str, RunConfig]]:
    """The order the kinds are timed in (dealt to the children in turn): first, in each group,
    its cheapest kind (the first to answer) and its cheapest pre-training kind (so that the
    group's pre-training is priced from a measured one), then the rest, cheapest first."""
    flops = {k: step_flops(c)["main"] for k, c in items}
    by_group: dict[str, list[tuple[str, RunConfig]]] = {}
    for key, cfg in sorted(items, key=lambda kc: (flops[kc[0]], kc[0])):
        by_group.setdefault(rate_group(cfg, threads), []).append((key, cfg))
    first, second, rest = [], [], []
    for kinds in by_group.values():
        first.append(kinds[0])
        pre = [kc for kc in kinds[1:] if kc[1].train.pretrain_steps]
        if pre and not kinds[0][1].train.pretrain_steps:
            second.append(pre[0])
        rest += [kc for kc in kinds[1:] if kc not in second]
    return first + second + sorted(rest, key=lambda kc: flops[kc[0]])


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

    @property
    def group(self) -> str:
        return rate_group(self.config, self.threads)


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


def _provisional(p: _Planned, entries: dict[str, dict[str, Any]]) -> Rates | None:
    """`p`'s kind priced from the measured kind of its group nearest in FLOPs (`scaled_rates`),
    or None where none of its group is measured yet."""
    import math

    flops = step_flops(p.config)
    same = [e for e in entries.values() if e.get("group") == p.group and e.get("flops")]
    if not same:
        return None
    source = min(same, key=lambda e: abs(math.log(max(e["flops"]["main"], 1.0) / max(flops["main"], 1.0))))
    try:
        return scaled_rates(Rates.from_json(source), source["flops"], flops)
    except (KeyError, TypeError):
        return None


def _from_entry(entry: dict[str, Any] | None) -> Rates | None:
    try:
        return None if entry is None else Rates.from_json(entry)
    except (KeyError, TypeError):
        return None  # written by an older version: measured again


def _rates(planned: list[_Planned], problems: list[str],
           measure: bool = True) -> tuple[dict[str, Rates | None], set[str], bool, bool]:
    """Each kind's rates: stored, else provisional (scaled from a measured kind of its group),
    else None; the provisional kinds; whether some kind is not measured, and whether that is
    being measured (with `measure`, the missing ones are measured now)."""
    book = rate_book()
    entries = book.entries()
    rates: dict[str, Rates | None] = {p.key: _from_entry(entries.get(p.key)) for p in planned}
    missing: dict[str, tuple[RunConfig, int]] = {}
    for p in planned:
        if rates[p.key] is None and p.key not in missing:
            missing[p.key] = (p.config, p.threads)
    failed = {k: book.errors[k] for k in missing if k in book.errors}
    if missing and measure:
        book.measure(missing)
    measuring = book.pending(set(missing))
    for key, error in failed.items():
        problems.append(f"the step rate of {key.split('|')[0]}/{key.split('|')[1]} could not be "
                        f"measured: {error}")
    provisional: set[str] = set()
    for p in planned:
        if rates[p.key] is None and p.key not in failed:
            rates[p.key] = _provisional(p, entries)
            if rates[p.key] is not None:
                provisional.add(p.key)
    for key in {p.key for p in planned}:
        for problem in (entries.get(key) or {}).get("problems", []):
            if problem not in problems:
                problems.append(problem)
    return rates, provisional, bool(missing), measuring or (bool(missing) and not failed)


def _predicted(p: _Planned, r: Rates) -> dict[str, float]:
    parts = predict(p.config, r, p.facts.num_transitions, p.facts.mean_episode_length)
    parts["start"] += ACTOR_START_S
    parts["total"] += ACTOR_START_S
    return parts


def _seconds(p: _Planned, r: Rates, factor: float = 1.0,
             provisional: bool = False) -> tuple[float, dict[str, Any]]:
    """The run's predicted wall time (times the machine's calibration `factor`), and its row of
    the estimate's `per_run`."""
    parts = _predicted(p, r)
    seconds = parts["total"] * factor
    return seconds, {"variant": p.config.variant, "dataset": p.config.dataset, "seed": p.config.seed,
                     "total_steps": p.config.train.total_steps, "seconds": round(seconds, 1),
                     "provisional": provisional,
                     "parts": {k: round(v, 3) for k, v in parts.items() if k != "total"}}


def calibration(session: Session, cpus_per_run: int) -> dict[str, Any]:
    """This machine's calibration: the median, over its last CALIBRATION_RUNS finished runs
    (succeeded in one attempt, their kind measured), of each run's wall seconds (started to
    finished, as the scheduler records them) over the seconds `predict` gives it from the stored
    rates. It carries what the timing of the kinds does not see: the controller, Ray's and
    MLflow's processes sharing the cores. Each run's ratio is kept in the rate book."""
    import statistics

    book = rate_book()
    instance = session.scalar(select(Meta.value).where(Meta.key == INSTANCE_KEY)) or "?"
    stored = {k: v for k, v in book.calibration_ratios().items() if k.startswith(instance + "/")}
    known = dict(stored)
    rows = session.execute(
        select(Run.id, Run.dataset, Run.started_at, Run.finished_at, Run.resolved_config)
        .where(Run.status == "succeeded", Run.attempts <= 1, Run.started_at.is_not(None),
               Run.finished_at.is_not(None), Run.resolved_config.is_not(None),
               Run.origin.is_(None))  # an imported run ran on another machine
        .order_by(Run.finished_at.desc()).limit(CALIBRATION_RUNS)).all()
    facts: dict[str, DatasetFacts | str] = {}
    recent: dict[str, float] = {}
    for run_id, dataset, started, finished, resolved in rows:
        name = f"{instance}/{run_id}"
        if name not in known:
            cfg = RunConfig.model_validate(resolved)
            threads = needs(cfg, cpus_per_run)[0]
            key = rate_key(cfg, threads)
            rates = book.get(key)
            if dataset not in facts:
                facts[dataset] = dataset_facts_or_problem(dataset)
            if rates is None or isinstance(facts[dataset], str):
                continue
            predicted = _predicted(_Planned(cfg, facts[dataset], threads, key, True), rates)["total"]
            known[name] = round((finished - started).total_seconds() / predicted, 4)
        recent[name] = known[name]
    if recent != stored:
        book.set_calibration(instance, recent)  # only the recent runs are kept
    if not recent:
        return {"factor": 1.0, "runs": 0}
    return {"factor": round(statistics.median(recent.values()), 3), "runs": len(recent)}


def estimate_sweep(session: Session, payload: SweepCreate,
                   cluster: dict[str, Any] | None = None, *, measure: bool = True) -> dict[str, Any]:
    """Runs, steps, evaluation episodes and the estimated wall time of `payload` on this cluster
    (`cluster`: the scheduler's Ray description, with its resources). `measure=False` prices
    from the rates already stored and starts no measurement (one would compete with trials).
    Kinds not measured yet are priced provisionally by FLOPs from a measured kind of their group
    (`provisional`, per run and in `kinds_provisional`); every run's seconds are multiplied by
    the machine's `calibration` factor, learnt from its finished runs."""
    cpus_per_run = get_settings().cpus_per_run
    problems: list[str] = []
    planned = _resolved(payload, problems, cpus_per_run)
    rates, provisional, missing, measuring = _rates(planned, problems, measure)
    slots, note = _slots(cluster, max((p.threads for p in planned), default=cpus_per_run))
    if note:
        problems.append(note)
    calib = calibration(session, cpus_per_run)
    priced = [_seconds(p, r, calib["factor"], p.key in provisional)
              for p in planned if (r := rates[p.key]) is not None]
    durations = [seconds for seconds, _ in priced]
    per_run = [row for _, row in priced]
    known = bool(planned) and all(r is not None for r in rates.values())
    if provisional and known:
        problems.append(f"{len(provisional)} of {len(rates)} kinds of run are priced provisionally, "
                        "from a measured kind scaled by FLOPs, until their own rates are measured")
    if calib["runs"]:
        problems.append(f"run times are multiplied by {calib['factor']:g}, the median of this "
                        f"machine's last {calib['runs']} finished runs' wall time over their estimate")
    book = rate_book()
    busy = book.busy()
    if busy and not measuring:
        problems.append("another dry run's kinds are being measured on this machine now: trials "
                        "started before that ends share the cores with it and run slower than priced")
    ahead = session.scalar(select(func.count()).select_from(Run).where(Run.status.in_(ACTIVE_STATUSES)))
    cpu_seconds = sum(d * p.threads for d, p in zip(durations, planned, strict=True)) if known else 0.0
    return {
        "runs": len(planned), "runnable": sum(p.runnable for p in planned),
        "total_steps": sum(p.config.train.total_steps for p in planned),
        "eval_episodes": sum((p.config.eval.episodes or 0) * len(p.config.evaluation_steps())
                             for p in planned),
        "slots": slots, "measuring": measuring,
        "kinds": len(rates), "kinds_measured": len(rates) - len(provisional) - sum(
            r is None for r in rates.values()),
        "kinds_provisional": len(provisional), "provisional": bool(provisional),
        "measure_seconds_left": book.seconds_left() if measuring else None,
        "measuring_any": busy,
        "wall_seconds": round(_makespan(durations, slots), 1) if known else None,
        "cpu_hours": round(cpu_seconds / 3600, 2) if known else None,
        "calibration": calib,
        "queued_ahead": int(ahead or 0), "machine": machine_id(), "per_run": per_run,
        "problems": problems,
    }
