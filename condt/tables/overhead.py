"""Table 7: the training-time overhead of each variant over DT, in minutes per run."""

from __future__ import annotations

from collections.abc import Iterable

from condt import paper
from condt.records import RunRecord
from condt.tables.budgets import AUTO_BUDGET, Selector, comparable
from condt.tables.cells import Row, order, per_seed, row
from condt.tables.statistics import welch_t_test


def _total_minutes(run: RunRecord) -> float | None:
    return None if run.total_seconds is None else float(run.total_seconds) / 60.0


def overhead_column(run: RunRecord) -> str:
    """Table 7's column for a run: pre-trained ConDT is ``condt_pretrain``, the rest their variant."""
    variant = str(run.variant)
    return "condt_pretrain" if variant == "condt" and int(run.pretrain_steps or 0) > 0 else variant


def overhead_table(runs: Iterable[RunRecord], budget: Selector = AUTO_BUDGET) -> list[Row]:
    """Table 7: mean minutes per run (training + evaluation, from ``time/total_seconds``).

    Rows have the `aggregate_table` keys (``paper_se`` is always None; ``p_vs_dt`` compares run
    times) plus ``gain_pct``: this column's % time over DT on the same dataset, ours, and
    ``paper_gain_pct``: the paper's reported % (ConDT columns only). Absolute minutes compare only
    for runs of the paper's length on comparable hardware; the % overhead is the portable number.
    """
    groups = per_seed(runs, _total_minutes, lambda r: True, overhead_column)
    rows = []
    for dataset, column in order("overhead", groups):
        cell = paper.paper_cell("overhead", dataset, column)
        r = row("overhead", dataset, column, groups.get((dataset, column), {}), budget,
                None if cell is None else cell.mean, None, cell is not None)
        paper_row = paper.OVERHEAD.get(dataset)
        r["paper_gain_pct"] = None if paper_row is None else paper_row.gain_pct(column)
        rows.append(r)
    dt = {r["dataset"]: r for r in rows if r["variant"] == "dt"}
    for r in rows:
        base = dt.get(r["dataset"])
        r["gain_pct"] = None
        if r["variant"] == "dt" or base is None or not comparable(r, base):
            continue
        if base["mean"] and r["mean"] is not None:
            r["gain_pct"] = 100.0 * (r["mean"] - base["mean"]) / base["mean"]
        r["p_vs_dt"] = welch_t_test(r["values"], base["values"])
    return rows
