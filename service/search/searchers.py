"""The searchers: which configurations a search runs.

* grid and random search: Tune's `BasicVariantGenerator` (seeded with the search's `seed`)
  expands the grid axes and samples the others, `num_samples` times, at submission (`expand`);
* Optuna: Tune's `OptunaSearch` suggests configurations as earlier ones finish (`Suggester`); its
  state is saved with Tune's own `save`/`restore`;
* a list (an ablation): the configurations as the search gives them, in its order (`expand`).
"""

from __future__ import annotations

import math
import pickle
import tempfile
from typing import Any

from condt.config import flatten
from service.search.space import dotted, grid_points, tune_space
from service.search.tune import import_tune, restored, saved

DEFAULT_MAX_CONCURRENT = 2  # Optuna: configurations in flight at once (each is seeds x cells runs)


def _never_called(config: dict[str, Any]) -> None:  # pragma: no cover - Tune's trainable slot
    raise RuntimeError("the service runs a search's trials itself")


def expand(search: dict[str, Any]) -> list[dict[str, Any]]:
    """Grid / random search: every configuration, in Tune's order, from Tune's
    `BasicVariantGenerator` seeded with the search's seed (the same payload gives the same
    configurations, so a dry run prices what will run); a list: its configurations, dotted."""
    if search.get("algorithm") == "list":
        return [flatten(c) for c in search["configurations"]]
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
            configs.append(dotted(trial.config, keys))
    return configs


def search_axes(search: dict[str, Any]) -> list[str]:
    """The keys a search's configurations differ in: its space's, or every key a listed
    configuration sets (in the order they first appear)."""
    if search.get("algorithm") == "list":
        return list(dict.fromkeys(k for c in search["configurations"] for k in flatten(c)))
    return list(search["space"])


def planned_configurations(search: dict[str, Any]) -> int:
    """How many configurations the search will run in all."""
    if search.get("algorithm") == "optuna":
        return int(search.get("num_samples", 1))
    if search.get("algorithm") == "list":
        return len(search["configurations"])
    return grid_points(search["space"]) * int(search.get("num_samples", 1))


def suggests_as_it_goes(search: dict[str, Any] | None) -> bool:
    """The searcher makes configurations while the search runs (Optuna), not all at submission."""
    return bool(search) and search.get("algorithm") == "optuna"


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
        state_of = pickle.loads(state) if state else {}
        if state_of.get("searcher"):
            restored(self.searcher, state_of["searcher"])
        self.completed: set[int] = set(state_of.get("completed", ()))

    def suggest(self, index: int) -> dict[str, Any] | None:
        suggestion = self.searcher.suggest(str(index))
        return None if suggestion is None else dotted(suggestion, self.search["space"])

    def complete(self, index: int, value: float | None) -> None:
        """Configuration `index` has ended: its result (None: every run failed)."""
        if value is None or not math.isfinite(value):
            self.searcher.on_trial_complete(str(index), None, error=True)
        else:
            self.searcher.on_trial_complete(str(index), {"objective": float(value)})
        self.completed.add(index)

    def dump(self) -> bytes:
        return pickle.dumps({"searcher": saved(self.searcher), "completed": sorted(self.completed)})
