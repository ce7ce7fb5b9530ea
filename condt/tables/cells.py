"""A table's cells from run records: which runs belong to a table, one number per seed, a row.

**How a table cell is made (Tables 1-3).** Each run record is one *training* seed. Its
evaluation history (one mean episode return per evaluation) is reduced to one number by
`select_eval` (``last``, ``best`` or ``avg_last_3``); the cell is then the mean of those numbers
across seeds with SE = sample std (ddof=1) / sqrt(n). The paper's "mu +- SE over three random
seeds" leaves open which seeds and which iteration; ``docs/fidelity.md`` item 27 explains
our choice.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

from condt import paper
from condt.config import VARIANTS
from condt.data.catalog import DATASETS, normalized_score
from condt.records import Budget, MainBudget, RunRecord
from condt.tables.budgets import Selector, budget_choices, choose, describe_budget, fidelity_of, size
from condt.tables.statistics import Score, mean_se

Row = dict[str, Any]
Cell = dict[Budget | None, dict[int, tuple[float, RunRecord]]]  # budget -> seed -> (value, record)


def run_history(run: RunRecord, score: Score) -> list[float | None]:
    if score == "return":
        return list(run.eval_history)
    if run.normalized_history:
        return list(run.normalized_history)
    if run.dataset not in DATASETS:
        return []
    return [None if v is None else normalized_score(run.dataset, float(v)) for v in run.eval_history]


def paper_numbers(table: str, dataset: str, variant: str,
                  score: Score) -> tuple[float | None, float | None]:
    cell = paper.paper_cell(table, dataset, variant)
    if cell is None:
        return None, None
    if score == "return":
        return cell.mean, cell.se
    if dataset not in DATASETS:
        return None, None
    spec = DATASETS[dataset]
    span = spec.ref_max_score - spec.ref_min_score
    return normalized_score(dataset, cell.mean), (None if cell.se is None else 100.0 * cell.se / span)


def belongs_to(run: RunRecord, table: str) -> bool:
    if run.dataset in paper.TABLES[table]:
        return True
    domain = DATASETS[run.dataset].domain if run.dataset in DATASETS else run.domain
    return domain == table


def per_seed(runs: Iterable[RunRecord], value: Callable[[RunRecord], float | None],
             keep: Callable[[RunRecord], bool], column: Callable[[RunRecord], str]
             ) -> dict[tuple[str, str], Cell]:
    """(dataset, column) -> budget -> seed -> (value, record). A later record of the same seed
    and budget wins."""
    out: dict[tuple[str, str], Cell] = {}
    for run in runs:
        if not keep(run):
            continue
        v = value(run)
        if v is None or not math.isfinite(v):
            continue
        cell = out.setdefault((run.dataset, column(run)), {})
        cell.setdefault(run.budget, {})[int(run.seed)] = (float(v), run)
    return out


def by_variant(run: RunRecord) -> str:
    return str(run.variant)


def table_budgets(runs: Iterable[RunRecord], table: str) -> list[dict[str, Any]]:
    """The main budgets present in a table's runs, largest first, with their run counts: the
    choices of a view control."""
    counts: dict[MainBudget | None, int] = {}
    for run in runs:
        if table == "overhead" or belongs_to(run, table):
            main = None if run.budget is None else run.budget.main
            counts[main] = counts.get(main, 0) + 1
    return budget_choices(counts)


def order(table: str, cells: Iterable[tuple[str, str]]) -> list[tuple[str, str]]:
    """The paper's cells in its order, then extra cells sorted (by dataset, then variant)."""
    columns = paper.table_variants(table)
    known = [(d, v) for d in paper.table_datasets(table) for v in columns]
    rank = {v: i for i, v in enumerate(VARIANTS + ("condt_pretrain",))}
    extra = sorted(set(cells) - set(known), key=lambda c: (c[0], rank.get(c[1], 99), c[1]))
    return known + extra


def row(table: str, dataset: str, variant: str, cell: Cell, selector: Selector,
        paper_mean: float | None, paper_se: float | None, in_paper: bool,
        preset: str = "auto") -> Row:
    """One API row: the chosen budget's seeds, their μ ± SE, the paper's numbers, provenance."""
    picked = choose(cell, selector, preset)
    chosen = picked[0] if picked else None
    ordered = sorted(cell[chosen].items()) if picked else []
    values = [v for _, (v, _) in ordered]
    mean, se, n = mean_se(values)
    records = [r for _, (_, r) in ordered]
    others = [{"budget": describe_budget(k, dataset, variant), "n": len(cell[k])}
              for k in sorted(cell, key=size, reverse=True) if not picked or k != chosen]
    return {"table": table, "dataset": dataset, "variant": variant, "mean": mean, "se": se, "n": n,
            "paper_mean": paper_mean, "paper_se": paper_se, "p_vs_dt": None, "in_paper": in_paper,
            "seeds": [s for s, _ in ordered], "values": values,
            "sources": sorted({str(r.dataset_source) for r in records if r.dataset_source}),
            "budget": describe_budget(chosen, dataset, variant), "other_budgets": others,
            "fidelity": fidelity_of(chosen),
            "target_returns": sorted({float(r.target_return) for r in records
                                      if r.target_return is not None}),
            "state_information": state_information(records), "imported": imported(records),
            "commits": commits(records)}


def imported(runs: Sequence[RunRecord]) -> dict[str, Any] | None:
    """How many of a cell's runs ran elsewhere (imported from a results bundle), and from which
    bundles: a cell that averages them with this instance's runs says so. None: all ran here."""
    bundles = [str(r.origin) for r in runs if r.origin]
    if not bundles:
        return None
    return {"n": len(bundles), "of": len(runs), "bundles": sorted(set(bundles))}


def commit_counts(counts: Mapping[str | None, int]) -> list[dict[str, Any]]:
    """``[{commit, runs}]``: most runs first (then by commit), the runs without a recorded commit
    (``commit`` None) last."""
    ordered = sorted(counts.items(), key=lambda kv: (kv[0] is None, -kv[1], kv[0] or ""))
    return [{"commit": commit, "runs": n} for commit, n in ordered if n]


def commits(runs: Sequence[RunRecord]) -> list[dict[str, Any]]:
    """The commits a cell's runs ran at (`RunRecord.commit`: each run's own MLflow ``git_sha``
    tag, not the commit reading them), each with its number of runs (`commit_counts`)."""
    return commit_counts(Counter(r.commit for r in runs))


def table_commits(rows: Iterable[Row]) -> list[dict[str, Any]]:
    """The commits of all the runs a table's cells average: the rows' ``commits`` summed (a run
    is in one cell of a table at most)."""
    total: Counter[str | None] = Counter()
    for r in rows:
        for c in r.get("commits") or []:
            total[c["commit"]] += int(c["runs"])
    return commit_counts(total)


def state_information(runs: Sequence[RunRecord]) -> dict[str, Any] | None:
    """A cell's state-information probe (``probe_history`` of its runs): the mean over seeds of
    the linear read-out of the GPT's input at initialisation, after pre-training and last; how
    many seeds lost the state (the non-linear reader of the pre-LayerNorm token fell beyond its
    interval, and no reader of that token kept it) and how many only hid it (the linear read-out
    fell, a reader of the pre-LayerNorm token did not); and in
    words what most of the seeds did (`condt.state_probe.state_information_summary`)."""
    from condt.state_probe import state_information_summary

    per_run = [state_information_summary(r.probe_history, int(r.pretrain_steps or 0)) for r in runs]
    per_run = [s for s in per_run if s["initial"] is not None]
    if not per_run:
        return None

    def avg(key: str) -> float | None:
        return mean_se([s[key] for s in per_run])[0]

    lost = [s for s in per_run if s["lost"]]
    hidden = sum(bool(s["hidden"]) for s in per_run)
    where = "pre-training" if sum(s["lost"] == "pretrain" for s in lost) * 2 >= len(lost) else "training"
    out = {"initial": avg("initial"), "after_pretrain": avg("after_pretrain"), "last": avg("last"),
           "n": len(per_run), "lost": len(lost), "hidden": hidden, "message": None}
    if len(lost) * 2 > len(per_run):
        out["message"] = (f"state information lost in {where} ({len(lost)} of {len(per_run)} seeds: "
                          "the non-linear reader of the pre-LayerNorm token fell, and no reader of "
                          "that token kept the state)")
    elif hidden * 2 > len(per_run):
        out["message"] = (f"state hidden, not erased ({hidden} of {len(per_run)} seeds: the linear "
                          "read-out fell, a reader of the pre-LayerNorm token did not)")
    return out
