"""Hyperparameter search: a sweep's `search` block, driven by Ray Tune's own objects.

A search sweep is a set of *configurations* (values of the search axes, dotted `RunConfig` keys),
each run for every variant x dataset x seed of the sweep. Tune makes every decision:

* **the space** is built with `ray.tune`'s domains (`grid_search`, `choice`, `uniform`,
  `loguniform`, ...) from the payload's JSON (`tune_space`);
* **grid and random search**: Tune's `BasicVariantGenerator` (seeded with the search's `seed`)
  expands the grid axes and samples the others, `num_samples` times, at submission
  (`expand`): every configuration and run is stored at once, so a restart has nothing to redo;
* **Optuna**: Tune's `OptunaSearch` suggests configurations as earlier ones finish (`Suggester`),
  at most `max_concurrent` in flight; a configuration's result is the mean of its runs' metric;
* **early stopping**: Tune's ASHA (`AsyncHyperBandScheduler`) judges each run at its rungs
  (`EarlyStopper`), one scheduler per variant x dataset (their metrics are not comparable across
  them); time is the run's main step, the result its latest value of the metric.

The service drives these objects from its own scheduler instead of running a Tune experiment, so
a search's runs keep the scheduler's guarantees (the database is the state, controller SIGKILLs,
per-run cancel and retry, one MLflow run per trial); docs/cluster.md says why and what it costs.
The objects are saved with Tune's own `save`/`restore` into the sweep's row, in the transaction
that records what they decided.

Importing this module does not import Ray Tune (seconds): the functions do, and `warm_up`
imports it in a background thread when the API starts, so that the first search submitted does
not wait for it.
"""

from __future__ import annotations

import importlib
import logging
import math
import pickle
import statistics
import tempfile
import threading
from collections.abc import Iterable
from pathlib import Path
from types import SimpleNamespace
from typing import Any

log = logging.getLogger(__name__)
SAMPLED_KINDS = ("choice", "uniform", "quniform", "loguniform", "qloguniform", "randint", "qrandint",
                 "lograndint", "qlograndint", "randn", "qrandn")
AXIS_KINDS = ("grid", *SAMPLED_KINDS)
DEFAULT_MAX_CONCURRENT = 2  # Optuna: configurations in flight at once (each is seeds x cells runs)


TUNE_MODULES = ("ray.tune", "ray.tune.schedulers", "ray.tune.search", "ray.tune.search.optuna", "optuna")
_import_lock = threading.Lock()
_imported = False


def import_tune() -> None:
    """Import Ray Tune's modules once, in one thread at a time: two threads importing its
    packages at once meet a partly initialised module (its imports are circular)."""
    global _imported
    if _imported:
        return
    with _import_lock:
        if not _imported:
            for name in TUNE_MODULES:
                importlib.import_module(name)
            _imported = True


def warm_up() -> threading.Thread:
    """`import_tune` in a daemon thread (a request that needs Tune meanwhile waits for it)."""
    def load() -> None:
        try:
            import_tune()
        except Exception:  # noqa: BLE001 - the first search says what is missing, if anything
            log.warning("Ray Tune could not be imported", exc_info=True)

    thread = threading.Thread(target=load, name="condt-tune-import", daemon=True)
    thread.start()
    return thread


# -- the space -------------------------------------------------------------------------------------
def axis_kind(axis: dict[str, Any]) -> tuple[str, list[Any]]:
    ((kind, args),) = axis.items()
    return kind, list(args)


def tune_domain(kind: str, args: list[Any]):
    """One axis as a Tune domain (or grid)."""
    import_tune()
    from ray import tune

    if kind == "grid":
        return tune.grid_search(args)
    if kind == "choice":
        return tune.choice(args)
    return getattr(tune, kind)(*args)


def tune_space(space: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The payload's axes (dotted keys) as a nested dict of Tune domains, as `tune.Tuner` takes."""
    nested: dict[str, Any] = {}
    for key, axis in space.items():
        node = nested
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = tune_domain(*axis_kind(axis))
    return nested


def _dotted(config: dict[str, Any], keys: Iterable[str]) -> dict[str, Any]:
    out = {}
    for key in keys:
        node: Any = config
        for part in key.split("."):
            node = node[part]
        out[key] = node.item() if hasattr(node, "item") else node  # numpy scalars from Tune
    return out


def _never_called(config: dict[str, Any]) -> None:  # pragma: no cover - Tune's trainable slot
    raise RuntimeError("the service runs a search's trials itself")


def expand(search: dict[str, Any]) -> list[dict[str, Any]]:
    """Grid / random search: every configuration, in Tune's order, from Tune's
    `BasicVariantGenerator` seeded with the search's seed (the same payload gives the same
    configurations, so a dry run prices what will run)."""
    import_tune()
    from ray.tune.search import BasicVariantGenerator

    keys = list(search["space"])
    generator = BasicVariantGenerator(random_state=search.get("seed", 0))
    # Tune writes a marker file where an experiment would store its results: here, not ~/ray_results
    with tempfile.TemporaryDirectory(prefix="condt-tune-") as storage:
        generator.add_configurations({"search": {
            "run": _never_called, "config": tune_space(search["space"]),
            "num_samples": search.get("num_samples", 1), "storage_path": storage}})
        configs = []
        while (trial := generator.next_trial()) is not None:
            configs.append(_dotted(trial.config, keys))
    return configs


def planned_configurations(search: dict[str, Any]) -> int:
    """How many configurations the search will run in all."""
    if search.get("algorithm") == "optuna":
        return int(search.get("num_samples", 1))
    grid = math.prod(len(axis_kind(a)[1]) for a in search["space"].values() if "grid" in a)
    return grid * int(search.get("num_samples", 1))


# -- Tune objects in the database -----------------------------------------------------------------
def _saved(obj) -> bytes:
    """`obj.save(path)` (Tune's checkpoint of a searcher or scheduler) as bytes."""
    with tempfile.TemporaryDirectory(prefix="condt-tune-") as d:
        path = Path(d) / "state.pkl"
        obj.save(str(path))
        return path.read_bytes()


def _restored(obj, data: bytes):
    with tempfile.TemporaryDirectory(prefix="condt-tune-") as d:
        path = Path(d) / "state.pkl"
        path.write_bytes(data)
        obj.restore(str(path))
    return obj


class Suggester:
    """Optuna through Tune's `OptunaSearch`: configuration `i` is Tune trial id ``str(i)``."""

    def __init__(self, search: dict[str, Any], state: bytes | None) -> None:
        import_tune()
        import optuna
        from optuna.samplers import TPESampler
        from ray.tune.search.optuna import OptunaSearch

        optuna.logging.set_verbosity(optuna.logging.WARNING)
        self.search = search
        self.searcher = OptunaSearch(
            space=OptunaSearch.convert_search_space(tune_space(search["space"])),
            metric="objective", mode=search.get("mode", "max"),
            sampler=TPESampler(seed=search.get("seed", 0)))
        saved = pickle.loads(state) if state else {}
        if saved.get("searcher"):
            _restored(self.searcher, saved["searcher"])
        self.completed: set[int] = set(saved.get("completed", ()))

    def suggest(self, index: int) -> dict[str, Any] | None:
        suggestion = self.searcher.suggest(str(index))
        return None if suggestion is None else _dotted(suggestion, self.search["space"])

    def complete(self, index: int, value: float | None) -> None:
        """Configuration `index` has ended: its result (None: every run failed)."""
        if value is None or not math.isfinite(value):
            self.searcher.on_trial_complete(str(index), None, error=True)
        else:
            self.searcher.on_trial_complete(str(index), {"objective": float(value)})
        self.completed.add(index)

    def dump(self) -> bytes:
        return pickle.dumps({"searcher": _saved(self.searcher), "completed": sorted(self.completed)})


class EarlyStopper:
    """ASHA (Tune's `AsyncHyperBandScheduler`), one per variant x dataset; a run is a Tune trial
    (id: its run id) whose time is its main step."""

    def __init__(self, search: dict[str, Any], state: bytes | None) -> None:
        self.search = search
        saved = pickle.loads(state) if state else {}
        self._saved: dict[str, bytes] = dict(saved.get("groups", {}))
        self._live: dict[str, Any] = {}
        self.added: set[str] = set(saved.get("added", ()))
        self.changed = False

    def _scheduler(self, group: str, max_t: int, grace_period: int):
        import_tune()
        from ray.tune.schedulers import ASHAScheduler

        if group not in self._live:
            options = self.search.get("asha") or {}
            sched = ASHAScheduler(time_attr="main_step", metric=self.search.get("metric"),
                                  mode=self.search.get("mode", "max"), max_t=max_t,
                                  grace_period=min(grace_period, max_t),
                                  reduction_factor=options.get("reduction_factor", 2.0))
            if group in self._saved:
                _restored(sched, self._saved[group])
            self._live[group] = sched
        return self._live[group]

    def consider(self, trial_id: str, group: str, main_step: int, value: float, *, max_t: int,
                 grace_period: int) -> str | None:
        """Tell ASHA the run's latest result; the reason to stop it, if ASHA says STOP."""
        import_tune()
        from ray.tune.schedulers import TrialScheduler

        if main_step <= 0 or main_step >= max_t or not math.isfinite(value):
            return None  # nothing to judge yet; at the end the run stops by itself
        sched = self._scheduler(group, max_t, grace_period)
        trial = SimpleNamespace(trial_id=trial_id)
        if trial_id not in self.added:
            sched.on_trial_add(None, trial)
            self.added.add(trial_id)
            self.changed = True
        rung = self._rung(sched, trial_id, main_step)
        action = sched.on_trial_result(None, trial, {"main_step": main_step, self.search["metric"]: value})
        if rung is not None:
            self.changed = True  # the value was recorded at a rung
        if action != TrialScheduler.STOP:
            return None
        milestone, cutoff, n = rung if rung is not None else (None, math.nan, 0)
        sign, side = (-1.0, "above") if self.search.get("mode", "max") == "min" else (1.0, "below")
        where = (f", {side} the cutoff {sign * cutoff:.4g} that {n} earlier run{'s' if n != 1 else ''} "
                 f"set at the rung of {milestone:g} main steps" if milestone is not None else "")
        return f"stopped early by ASHA at main step {main_step}: {self.search['metric']} = {value:.4g}{where}"

    @staticmethod
    def _rung(sched, trial_id: str, main_step: int) -> tuple[float, float, int] | None:
        """The rung this result is recorded at (milestone, cutoff, runs recorded), if any:
        ASHA's own bookkeeping, read to say why it stopped a run."""
        bracket = sched._trial_info.get(trial_id)
        for milestone, recorded in getattr(bracket, "_rungs", ()):
            if main_step < milestone or trial_id in recorded:
                continue
            cutoff = bracket.cutoff(recorded)
            return milestone, (float(cutoff) if cutoff is not None else math.nan), len(recorded)
        return None

    def dump(self) -> bytes:
        groups = dict(self._saved)
        for group, sched in self._live.items():
            groups[group] = _saved(sched)
        return pickle.dumps({"groups": groups, "added": sorted(self.added)})


def grace_period(search: dict[str, Any], eval_steps: list[int], log_every: int) -> int:
    """Main steps before ASHA may stop a run: as given, else the run's first evaluation (an
    eval/ metric) or its first logged step (a loss or similarity)."""
    given = (search.get("asha") or {}).get("grace_period")
    if given:
        return int(given)
    if search["metric"].startswith("eval/") and eval_steps:
        return eval_steps[0]
    return max(1, log_every)


# -- results --------------------------------------------------------------------------------------
def run_value(metric: str, latest_metrics: dict[str, Any] | None) -> float | None:
    """The run's result: its latest value of the metric (the final evaluation once it finished;
    the value it was stopped at when ASHA stopped it)."""
    value = (latest_metrics or {}).get(metric)
    return float(value) if isinstance(value, (int, float)) and math.isfinite(value) else None


def mean_se(values: list[float]) -> tuple[float | None, float | None]:
    if not values:
        return None, None
    mean = statistics.fmean(values)
    se = statistics.stdev(values) / math.sqrt(len(values)) if len(values) > 1 else None
    return mean, se


def configuration_result(metric: str, runs: list[Any]) -> float | None:
    """What Optuna is told of a finished configuration: the mean of its runs' results (finished
    and early-stopped runs; failed ones have none)."""
    values = [v for r in runs if r.status in ("succeeded", "stopped")
              if (v := run_value(metric, r.latest_metrics)) is not None]
    return statistics.fmean(values) if values else None
