"""The paper's results tables from run records: mu +- SE per cell, significance, verdicts.

Pure numpy / scipy: no web, Ray or MLflow here. Callers hand in `condt.records.RunRecord`s,
built once from their own rows (the service's are `service.results.run_record`). One module
per subject:

* `condt.tables.statistics`: μ ± SE, Welch's t-test, one seed's score from its evaluations
  (the one home of μ ± SE in the project);
* `condt.tables.budgets`: which budget a cell shows, its description, what compares;
* `condt.tables.cells`: which runs belong to a table, one value per seed, one row per cell;
* `condt.tables.aggregate`: Tables 1-3; `condt.tables.overhead`: Table 7;
* `condt.tables.curves`: learning and probe curves over steps;
* `condt.tables.verdicts`: the paper's claims, its average gains, paper vs reference preset.

**Budgets are part of the result.** A record's ``budget`` (fidelity, main steps, pre-training
steps, evaluation episodes) says how much training its number cost. A cell never averages runs of
different budgets: it takes one, by default the largest with at least two seeds (the budgets a
cell holds are listed beside it), and reports it with its fraction of the paper's protocol. A
comparison between cells of different main budgets is not tested, and a verdict on budgets
shorter than the paper's says so.
"""

from __future__ import annotations

from condt.records import Budget, MainBudget, RunRecord
from condt.tables.aggregate import aggregate_table
from condt.tables.budgets import (
    AUTO_BUDGET,
    PRESETS_SHOWN,
    Selector,
    comparable,
    describe_budget,
    paper_protocol,
    parse_selector,
    selector_key,
)
from condt.tables.cells import Row, state_information, table_budgets
from condt.tables.curves import learning_curves, probe_curves
from condt.tables.overhead import overhead_column, overhead_table
from condt.tables.statistics import VIEWS, Score, View, mean_se, select_eval, welch_t_test
from condt.tables.verdicts import average_gains, preset_comparisons, verdicts

__all__ = [
    "AUTO_BUDGET", "PRESETS_SHOWN", "VIEWS", "Budget", "MainBudget", "Row", "RunRecord", "Score",
    "Selector", "View", "aggregate_table", "average_gains", "comparable", "describe_budget",
    "learning_curves", "mean_se", "overhead_column", "overhead_table", "paper_protocol",
    "parse_selector", "preset_comparisons", "probe_curves", "select_eval", "selector_key",
    "state_information", "table_budgets", "verdicts", "welch_t_test",
]
