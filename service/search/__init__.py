"""Hyperparameter search: a sweep's `search` block, driven by Ray Tune's own objects.

A search sweep is a set of *configurations* (values of the search axes, dotted `RunConfig` keys),
each run for every variant x dataset x seed of the sweep. Tune makes every decision; the package
is laid out in its vocabulary:

* `space`: the axis grammar (``{"loguniform": [1e-5, 1e-3]}``, ...), checked without Tune, and the
  same axes as `ray.tune` domains (`grid_search`, `choice`, `uniform`, `loguniform`, ...);
* `spec`: the `search` block of a submission (`SearchSpec`): space, algorithm, metric, ASHA;
* `searchers`: grid and random search through Tune's `BasicVariantGenerator` (seeded with the
  search's `seed`; every configuration is stored at submission, so a restart has nothing to redo),
  and Optuna through Tune's `OptunaSearch`, which suggests configurations as earlier ones finish,
  at most `max_concurrent` in flight (a configuration's result is the mean of its runs' metric);
* `stopping`: early stopping by Tune's ASHA (`AsyncHyperBandScheduler`), one scheduler per
  variant x dataset (their metrics are not comparable across them); time is the run's main step,
  the result its latest value of the metric;
* `runs`: those objects applied to the database's rows (new configurations' runs, stopped runs),
  and the configurations ranked by the mean +- SE of their runs (the scheduler calls them on each
  tick, `service.scheduler.searches`);
* `tune`: Tune imported once, in the background, and its objects saved to bytes.

The service drives these objects from its own scheduler instead of running a Tune experiment, so
a search's runs keep the scheduler's guarantees (the database is the state, controller SIGKILLs,
per-run cancel and retry, one MLflow run per trial); docs/cluster.md says why and what it costs.
The objects are saved with Tune's own `save`/`restore` into the sweep's row, in the transaction
that records what they decided.

Importing the package does not import Ray Tune (seconds): the functions do, and `warm_up`
imports it in a background thread when the API starts, so that the first search submitted does
not wait for it.
"""

from service.search.tune import import_tune, warm_up

__all__ = ["import_tune", "warm_up"]
