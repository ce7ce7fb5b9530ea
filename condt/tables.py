"""The paper's results tables from run records: mu +- SE per cell, significance, verdicts.

Pure numpy / scipy: no web, Ray or MLflow here. Callers hand in plain run records.

**How a table cell is made (Tables 1-3).** Each run record is one *training* seed. Its
evaluation history (one mean episode return per evaluation) is reduced to one number by
`select_eval` (``last``, ``best`` or ``avg_last_3``); the cell is then the mean of those numbers
across seeds with SE = sample std (ddof=1) / sqrt(n). The paper's "mu +- SE over three random
seeds" leaves open which seeds and which iteration; ``docs/fidelity.md`` item 27 explains
our choice.

A run record is a mapping with ``dataset``, ``variant``, ``seed``, ``eval_history`` (list of
floats) and optionally ``normalized_history``, ``time/total_seconds`` (or ``total_seconds``),
``pretrain_steps`` (or ``train.pretrain_steps``), ``dataset_source`` and ``domain``.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any, Literal

import numpy as np
from scipy import stats

from condt import paper
from condt.config import VARIANT_LABELS, VARIANTS
from condt.data.catalog import DATASETS, normalized_score

View = Literal["last", "best", "avg_last_3"]
Score = Literal["return", "normalized"]
VIEWS: tuple[str, ...] = ("last", "best", "avg_last_3")
RunRecord = Mapping[str, Any]
Row = dict[str, Any]


# -- aggregation --------------------------------------------------------------------------------
def _finite(values: Iterable[float | None]) -> np.ndarray:
    arr = np.asarray([float(v) for v in values if v is not None], dtype=np.float64)
    return arr[np.isfinite(arr)]


def mean_se(values: Iterable[float | None]) -> tuple[float | None, float | None, int]:
    """(mean, SE, n) with SE = sample std (ddof=1) / sqrt(n), as the paper's mu +- SE.

    ``None`` and non-finite values are dropped. n = 0 gives (None, None, 0); n = 1 gives
    (value, None, 1): one seed has no spread to estimate, so the SE is undefined, not 0.
    """
    x = _finite(values)
    n = int(x.size)
    if n == 0:
        return None, None, 0
    mean = float(x.mean())
    if n == 1:
        return mean, None, 1
    return mean, float(x.std(ddof=1) / math.sqrt(n)), n


def welch_t_test(a: Iterable[float | None], b: Iterable[float | None],
                 alternative: Literal["two-sided", "greater", "less"] = "two-sided") -> float | None:
    """p-value of Welch's unequal-variance t-test of `a` against `b` (scipy ``ttest_ind``).

    ``alternative="greater"`` tests mean(a) > mean(b). ``None`` when either side has fewer than
    two values, or when both sides have zero variance (the t statistic is undefined).
    """
    x, y = _finite(a), _finite(b)
    if x.size < 2 or y.size < 2:
        return None
    if np.ptp(x) == 0 and np.ptp(y) == 0:
        return None
    with warnings.catch_warnings():  # one constant side is fine for Welch; scipy warns anyway
        warnings.simplefilter("ignore", RuntimeWarning)
        p = stats.ttest_ind(x, y, equal_var=False, alternative=alternative).pvalue
    return None if not np.isfinite(p) else float(p)


def select_eval(history: Sequence[float | None], view: View = "last") -> float | None:
    """One training seed's score from its per-evaluation values (in evaluation order).

    ``last``: the final evaluation; ``best``: the maximum over evaluations (optimistic: it selects
    on the test metric); ``avg_last_3``: the mean of the last three (fewer if fewer exist).
    ``None`` for a run with no finite evaluation yet. Cells aggregate these across seeds.
    """
    if view not in VIEWS:
        raise ValueError(f"unknown view '{view}'; use one of: {', '.join(VIEWS)}")
    x = _finite(history)
    if x.size == 0:
        return None
    if view == "last":
        return float(x[-1])
    if view == "best":
        return float(x.max())
    return float(x[-3:].mean())


def _run_history(run: RunRecord, score: Score) -> list[float | None]:
    if score == "return":
        return list(run.get("eval_history") or [])
    if run.get("normalized_history"):
        return list(run["normalized_history"])
    dataset = run["dataset"]
    if dataset not in DATASETS:
        return []
    return [None if v is None else normalized_score(dataset, float(v))
            for v in run.get("eval_history") or []]


def _paper_numbers(table: str, dataset: str, variant: str,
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


def _belongs_to(run: RunRecord, table: str) -> bool:
    dataset = run["dataset"]
    if dataset in paper.TABLES[table]:
        return True
    domain = DATASETS[dataset].domain if dataset in DATASETS else run.get("domain")
    return domain == table


def _per_seed(runs: Iterable[RunRecord], value: Callable[[RunRecord], float | None],
              keep: Callable[[RunRecord], bool], column: Callable[[RunRecord], str]
              ) -> dict[tuple[str, str], dict[int, tuple[float, RunRecord]]]:
    """(dataset, column) -> seed -> (value, record). A later record of the same seed wins."""
    out: dict[tuple[str, str], dict[int, tuple[float, RunRecord]]] = {}
    for run in runs:
        if not keep(run):
            continue
        v = value(run)
        if v is None or not math.isfinite(v):
            continue
        out.setdefault((run["dataset"], column(run)), {})[int(run["seed"])] = (float(v), run)
    return out


def _row(table: str, dataset: str, variant: str, seeds: Mapping[int, tuple[float, RunRecord]],
         paper_mean: float | None, paper_se: float | None, in_paper: bool) -> Row:
    ordered = sorted(seeds.items())
    values = [v for _, (v, _) in ordered]
    mean, se, n = mean_se(values)
    sources = sorted({str(r["dataset_source"]) for _, (_, r) in ordered if r.get("dataset_source")})
    return {"table": table, "dataset": dataset, "variant": variant, "mean": mean, "se": se, "n": n,
            "paper_mean": paper_mean, "paper_se": paper_se, "p_vs_dt": None, "in_paper": in_paper,
            "seeds": [s for s, _ in ordered], "values": values, "sources": sources}


def _order(table: str, cells: Iterable[tuple[str, str]]) -> list[tuple[str, str]]:
    """The paper's cells in its order, then extra cells sorted (by dataset, then variant)."""
    columns = paper.table_variants(table)
    known = [(d, v) for d in paper.table_datasets(table) for v in columns]
    rank = {v: i for i, v in enumerate(VARIANTS + ("condt_pretrain",))}
    extra = sorted(set(cells) - set(known), key=lambda c: (c[0], rank.get(c[1], 99), c[1]))
    return known + extra


def aggregate_table(runs: Iterable[RunRecord], table: str, view: View = "last",
                    score: Score = "return") -> list[Row]:
    """Rows ``{dataset, variant, mean, se, n, paper_mean, paper_se, p_vs_dt, ...}`` for a table.

    Every cell the paper reports is a row even without runs (``mean`` None, ``n`` 0), in the
    paper's order; (dataset, variant) pairs that were run but are not in the paper's table (a
    variant the table lacks, another dataset of the table's domain) follow with ``in_paper`` False
    and no paper numbers. ``p_vs_dt`` is the two-sided Welch p of the variant's per-seed values
    against DT's on the same dataset. ``score="normalized"`` uses D4RL-normalised scores (x100) for
    ours and for the paper's numbers. Extra keys: ``table``, ``in_paper``, ``seeds``, ``values``,
    ``sources`` (the runs' ``dataset_source`` tags: numbers from different data do not compare).
    ``table="overhead"`` gives `overhead_table` (Table 7).
    """
    if table == "overhead":
        return overhead_table(runs)
    if table not in paper.TABLES:
        raise ValueError(f"unknown table '{table}'; tables: {', '.join(paper.TABLE_NAMES)}")
    if score not in ("return", "normalized"):
        raise ValueError("score must be 'return' or 'normalized'")
    groups = _per_seed(runs, lambda r: select_eval(_run_history(r, score), view),
                       lambda r: _belongs_to(r, table), lambda r: str(r["variant"]))
    rows = []
    for dataset, variant in _order(table, groups):
        p_mean, p_se = _paper_numbers(table, dataset, variant, score)
        in_paper = paper.paper_cell(table, dataset, variant) is not None
        rows.append(_row(table, dataset, variant, groups.get((dataset, variant), {}), p_mean, p_se,
                         in_paper))
    dt_values = {r["dataset"]: r["values"] for r in rows if r["variant"] == "dt"}
    for r in rows:
        if r["variant"] != "dt":
            r["p_vs_dt"] = welch_t_test(r["values"], dt_values.get(r["dataset"], []))
    return rows


def _total_minutes(run: RunRecord) -> float | None:
    seconds = run.get("time/total_seconds", run.get("total_seconds"))
    return None if seconds is None else float(seconds) / 60.0


def overhead_column(run: RunRecord) -> str:
    """Table 7's column for a run: pre-trained ConDT is ``condt_pretrain``, the rest their variant."""
    variant = str(run["variant"])
    pretrain = run.get("pretrain_steps", run.get("train.pretrain_steps")) or 0
    return "condt_pretrain" if variant == "condt" and int(pretrain) > 0 else variant


def overhead_table(runs: Iterable[RunRecord]) -> list[Row]:
    """Table 7: mean minutes per run (training + evaluation, from ``time/total_seconds``).

    Rows have the `aggregate_table` keys (``paper_se`` is always None; ``p_vs_dt`` compares run
    times) plus ``gain_pct``: this column's % time over DT on the same dataset, ours, and
    ``paper_gain_pct``: the paper's reported % (ConDT columns only). Absolute minutes compare only
    for runs of the paper's length on comparable hardware; the % overhead is the portable number.
    """
    groups = _per_seed(runs, _total_minutes, lambda r: True, overhead_column)
    rows = []
    for dataset, column in _order("overhead", groups):
        cell = paper.paper_cell("overhead", dataset, column)
        row = _row("overhead", dataset, column, groups.get((dataset, column), {}),
                   None if cell is None else cell.mean, None, cell is not None)
        paper_row = paper.OVERHEAD.get(dataset)
        row["paper_gain_pct"] = None if paper_row is None else paper_row.gain_pct(column)
        rows.append(row)
    dt = {r["dataset"]: r for r in rows if r["variant"] == "dt"}
    for r in rows:
        base = dt.get(r["dataset"])
        r["gain_pct"] = None
        if r["variant"] == "dt" or base is None:
            continue
        if base["mean"] and r["mean"] is not None:
            r["gain_pct"] = 100.0 * (r["mean"] - base["mean"]) / base["mean"]
        r["p_vs_dt"] = welch_t_test(r["values"], base["values"])
    return rows


# -- verdicts -----------------------------------------------------------------------------------
def _one_sided(p_two_sided: float | None, diff: float) -> float | None:
    """p of H1: diff > 0, from a two-sided t-test p (the t distribution is symmetric)."""
    if p_two_sided is None:
        return None
    return p_two_sided / 2.0 if diff > 0 else 1.0 - p_two_sided / 2.0


def _paper_p(a: Row | None, b: Row | None) -> float | None:
    """One-sided Welch p of the paper's own claim a > b from its mu +- SE, assuming 3 seeds
    (std = SE * sqrt(3))."""
    if not a or not b or not a["paper_se"] or not b["paper_se"]:
        return None
    n = paper.PAPER_SEEDS
    res = stats.ttest_ind_from_stats(a["paper_mean"], a["paper_se"] * math.sqrt(n), n,
                                     b["paper_mean"], b["paper_se"] * math.sqrt(n), n,
                                     equal_var=False, alternative="greater")
    return float(res.pvalue)


def _paper_diff(a: Row | None, b: Row | None) -> float | None:
    if not a or not b or a["paper_mean"] is None or b["paper_mean"] is None:
        return None
    return a["paper_mean"] - b["paper_mean"]


def verdicts(rows: Sequence[Row], claims: Iterable[paper.Claim] | None = None,
             alpha: float = 0.05) -> list[dict[str, Any]]:
    """A verdict for each paper claim "`better` > `than` on `dataset`" (default: `paper.CLAIMS`
    of the tables present in `rows`).

    The paper claims a direction, so the test is one-sided: p = P(a difference this large in
    favour of `better` | equal means), from Welch's t-test on the per-seed values.

    * ``reproduced``: p < alpha (our `better` beats `than`, significantly);
    * ``not reproduced``: the opposite one-sided test is significant (ours go the other way);
    * ``inconclusive``: neither, or fewer than two seeds on a side (no test possible);
    * ``no data``: no run for one of the two cells.

    ``paper_diff`` and ``paper_p`` are the difference and the same one-sided test on the paper's
    own mu +- SE (in the rows' units), assuming 3 seeds: some of the paper's claims are not
    significant by its own numbers.
    """
    cells = {(r["table"], r["dataset"], r["variant"]): r for r in rows}
    tables = {r["table"] for r in rows}
    chosen = [c for c in paper.CLAIMS if c.table in tables] if claims is None else list(claims)
    out = []
    for c in chosen:
        a, b = cells.get((c.table, c.dataset, c.better)), cells.get((c.table, c.dataset, c.than))
        na, nb = (a or {}).get("n", 0), (b or {}).get("n", 0)
        diff = None if not (na and nb) else a["mean"] - b["mean"]
        p = None
        if diff is None:
            verdict = "no data"
        else:
            p = _one_sided(welch_t_test(a["values"], b["values"]), diff)
            if p is None:
                verdict = "inconclusive"
            elif p < alpha:
                verdict = "reproduced"
            elif 1.0 - p < alpha:
                verdict = "not reproduced"
            else:
                verdict = "inconclusive"
        label = f"{VARIANT_LABELS.get(c.better, c.better)} > {VARIANT_LABELS.get(c.than, c.than)}"
        text = f"{label} on {c.dataset}: {verdict}"
        if p is not None:
            text += f" (p = {p:.3g}, one-sided Welch, n = {na} vs {nb})"
        direction = None if diff is None else ("same" if diff > 0 else "opposite")
        out.append({"table": c.table, "dataset": c.dataset, "better": c.better, "than": c.than,
                    "verdict": verdict, "p_value": p, "diff": diff, "direction": direction,
                    "n_better": na, "n_than": nb,
                    "paper_diff": _paper_diff(a, b), "paper_p": _paper_p(a, b), "text": text})
    return out


def average_gains(rows: Sequence[Row]) -> list[dict[str, Any]]:
    """The abstract's "ConDT outperforms DT by 10 % / 39 % / 20 %", ours beside the paper's.

    Ours is the mean over datasets of (mean_condt - mean_dt) / |mean_dt| x 100, over the datasets
    of the table where both have runs (the paper's figures are this mean over all its datasets).
    """
    cells = {(r["table"], r["dataset"], r["variant"]): r for r in rows}
    tables = {r["table"] for r in rows}
    out = []
    for claim in paper.AVERAGE_GAIN_CLAIMS:
        if claim.table not in tables:
            continue
        gains = []
        for dataset in paper.table_datasets(claim.table):
            a = cells.get((claim.table, dataset, claim.variant))
            b = cells.get((claim.table, dataset, claim.than))
            if a and b and a["n"] and b["n"] and b["mean"]:
                gains.append(100.0 * (a["mean"] - b["mean"]) / abs(b["mean"]))
        out.append({"table": claim.table, "variant": claim.variant, "than": claim.than,
                    "paper_pct": claim.gain_pct, "ours_pct": float(np.mean(gains)) if gains else None,
                    "datasets_used": len(gains), "datasets_total": len(paper.table_datasets(claim.table))})
    return out
