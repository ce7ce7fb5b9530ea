"""What a sweep will cost before it is submitted: `POST /api/sweeps?dry_run=true`,
`condt sweep submit --dry-run` and the form's "Estimate cost".

Every run is planned and resolved as at submission (`service.plan`, in the same order), priced
with this machine's measured rates (`condt.throughput`: seconds per pre-training step, main step,
evaluation step, probe, and the load) and laid out on the cluster's parallel slots in submission
order, as the scheduler starts them. Rates are measured once per kind of run and machine, by
child processes that run the real trainer for a few steps on a stand-in dataset of the kind's
shapes, one child per slot (two children of one thread on two cores, so each kind is timed
sharing the cores as a sweep's trials share them), and kept in the rate book
(``$CONDT_HOME/step_rates.json`` by default). While they measure, a kind not measured yet is
priced provisionally from a measured kind of its group scaled by FLOPs
(`condt.throughput.scaled_rates`), and the answer says how far the measuring is
(`kinds_measured`, `kinds_provisional`, `measure_seconds_left`). Every run's price is multiplied
by the machine's calibration: the median, over its recent finished runs, of wall seconds over
predicted seconds, which carries what timing the kinds cannot see (the controller, Ray's and
MLflow's processes beside the trials). Runs already queued say how many wait ahead of the sweep;
its price is for the sweep alone.

By subject:

- `models`: the answer, typed (`SweepEstimate`), the one definition the API returns and the
  client reads;
- `datasets`: each dataset's catalog entry and facts, looked up once per estimate;
- `runs`: the priced plan: the runs resolved, and their kinds (one rate each);
- `rates`: the rate book on disk;
- `measuring`: the child processes that measure the rates, in which order, and the one
  measurer of the service's rate book (`measurer`, `rate_book`);
- `pricing`: each kind's rates (measured or provisional), each run's seconds, the slots;
- `calibration`: the machine's factor from its finished runs;
- `answer`: `estimate_sweep`, the steps in order, their problems gathered into the answer.

The core (`condt.throughput`) does the measuring itself and the cost model (FLOPs, `predict`):
the child process runs it without the service.

The names below are this package's entry points, each imported from its module when first
used: `condt sweep` reads `SweepEstimate` without loading the estimate's machinery (SQLAlchemy,
the presets).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from service.estimate.answer import estimate_sweep
    from service.estimate.datasets import assumed_facts
    from service.estimate.measuring import (
        QUICK_PROBE_FLOPS,
        Measurer,
        measure_order,
        measurer,
        quick_probes,
        rate_book,
    )
    from service.estimate.models import Calibration, RunEstimate, RunParts, SweepEstimate
    from service.estimate.pricing import ACTOR_START_S, WARM_START_S
    from service.estimate.rates import RateBook
    from service.estimate.runs import Kind, priced_plan

__all__ = ["ACTOR_START_S", "QUICK_PROBE_FLOPS", "WARM_START_S", "Calibration", "Kind", "Measurer",
           "RateBook", "RunEstimate", "RunParts", "SweepEstimate", "assumed_facts", "estimate_sweep",
           "measure_order", "measurer", "priced_plan", "quick_probes", "rate_book"]
_MODULES = {"estimate_sweep": "answer", "assumed_facts": "datasets", "QUICK_PROBE_FLOPS": "measuring",
            "Measurer": "measuring", "measure_order": "measuring", "measurer": "measuring",
            "quick_probes": "measuring", "rate_book": "measuring", "Calibration": "models",
            "RunEstimate": "models", "RunParts": "models", "SweepEstimate": "models",
            "ACTOR_START_S": "pricing", "WARM_START_S": "pricing", "RateBook": "rates", "Kind": "runs",
            "priced_plan": "runs"}


def __getattr__(name: str) -> Any:
    if name not in _MODULES:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_MODULES[name]}"), name)
