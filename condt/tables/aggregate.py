"""Tables 1-3 from run records: every cell the paper reports, ours beside the paper's."""

from __future__ import annotations

from collections.abc import Iterable

from condt import paper
from condt.records import RunRecord
from condt.tables.budgets import AUTO_BUDGET, Selector, comparable
from condt.tables.cells import Row, belongs_to, by_variant, order, paper_numbers, per_seed, row, run_history
from condt.tables.overhead import overhead_table
from condt.tables.statistics import Score, View, select_eval, welch_t_test


def aggregate_table(runs: Iterable[RunRecord], table: str, view: View = "last",
                    score: Score = "return", budget: Selector = AUTO_BUDGET,
                    preset: str = "auto") -> list[Row]:
    """Rows ``{dataset, variant, mean, se, n, paper_mean, paper_se, p_vs_dt, ...}`` for a table.

    Every cell the paper reports is a row even without runs (``mean`` None, ``n`` 0), in the
    paper's order; (dataset, variant) pairs that were run but are not in the paper's table (a
    variant the table lacks, another dataset of the table's domain) follow with ``in_paper`` False
    and no paper numbers. ``p_vs_dt`` is the two-sided Welch p of the variant's per-seed values
    against DT's on the same dataset. ``score="normalized"`` uses D4RL-normalised scores (x100) for
    ours and for the paper's numbers. Extra keys: ``table``, ``in_paper``, ``seeds``, ``values``,
    ``sources`` (the runs' ``dataset_source`` tags: numbers from different data do not compare),
    ``budget`` (`describe_budget` of the runs the cell averages, chosen by `budget`: "auto" or a
    `condt.records.MainBudget`) and ``other_budgets`` (the cell's other budgets with their seed
    counts), ``fidelity`` (the preset of those runs: `preset` "paper" or "reference" keeps one,
    "auto" takes the chosen budget's), ``target_returns`` (the g_1 those runs were evaluated
    with), ``state_information`` (`state_information` of those runs), ``imported`` (how many of
    them came from results bundles, and which: `condt.tables.cells.imported`; None when all ran here)
    and ``commits`` (the commits those runs ran at, with their counts: `condt.tables.cells.commits`).
    ``p_vs_dt`` is None between cells of different main budgets.
    ``table="overhead"`` gives `overhead_table` (Table 7).
    """
    if table == "overhead":
        return overhead_table(runs, budget)
    if table not in paper.TABLES:
        raise ValueError(f"unknown table '{table}'; tables: {', '.join(paper.TABLE_NAMES)}")
    if score not in ("return", "normalized"):
        raise ValueError("score must be 'return' or 'normalized'")
    groups = per_seed(runs, lambda r: select_eval(run_history(r, score), view),
                      lambda r: belongs_to(r, table), by_variant)
    rows = []
    for dataset, variant in order(table, groups):
        p_mean, p_se = paper_numbers(table, dataset, variant, score)
        in_paper = paper.paper_cell(table, dataset, variant) is not None
        rows.append(row(table, dataset, variant, groups.get((dataset, variant), {}), budget,
                        p_mean, p_se, in_paper, preset))
    dt_rows = {r["dataset"]: r for r in rows if r["variant"] == "dt"}
    for r in rows:
        dt = dt_rows.get(r["dataset"])
        if r["variant"] != "dt" and dt is not None and comparable(r, dt):
            r["p_vs_dt"] = welch_t_test(r["values"], dt["values"])
    return rows
