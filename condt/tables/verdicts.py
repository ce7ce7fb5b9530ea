"""Verdicts: the paper's claims tested on our cells, its average gains beside ours, and the
paper's recipe beside the authors' code's where a cell has runs of both presets."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from condt import paper
from condt.config import VARIANT_LABELS
from condt.records import RunRecord
from condt.tables.budgets import comparable, percent
from condt.tables.cells import Row, belongs_to, by_variant, order, per_seed, run_history
from condt.tables.statistics import Score, View, mean_se, one_sided, select_eval, welch_t_test


def _paper_p(a: Row | None, b: Row | None) -> float | None:
    """One-sided Welch p of the paper's own claim a > b from its mu +- SE, assuming 3 seeds
    (std = SE * sqrt(3))."""
    if not a or not b or not a["paper_se"] or not b["paper_se"]:
        return None
    from scipy import stats  # here, as in `welch_t_test`: the API starts without scipy.stats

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
        same_budget = comparable(a, b)
        if diff is None:
            verdict = "no data"
        elif not same_budget:  # different training budgets: no fair comparison
            verdict, diff = "inconclusive", None
        else:
            p = one_sided(welch_t_test(a["values"], b["values"]), diff)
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
        budgets = [((r or {}).get("budget") or {}) for r in (a, b)]
        short = any(b_.get("short") for b_ in budgets)
        if na and nb and not same_budget:
            text += " (the two cells were trained on different budgets: pick one above)"
        elif short and na and nb:
            fraction = budgets[0].get("fraction")
            text += (" — short budget" + (f" ({percent(fraction)} of the paper's steps)"
                                          if fraction is not None else ""))
        direction = None if diff is None else ("same" if diff > 0 else "opposite")
        out.append({"table": c.table, "dataset": c.dataset, "better": c.better, "than": c.than,
                    "verdict": verdict, "p_value": p, "diff": diff, "direction": direction,
                    "n_better": na, "n_than": nb, "short_budget": short, "same_budget": same_budget,
                    "budget": budgets[0] or None,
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


def preset_comparisons(runs: Iterable[RunRecord], table: str, view: View = "last",
                       score: Score = "return", alpha: float = 0.05) -> list[dict[str, Any]]:
    """The paper's recipe beside the authors' code's: for every cell with runs of both presets
    at the same main steps, pre-training steps and evaluation episodes (the largest such budget),
    ``{dataset, variant, steps, pretrain_steps, eval_episodes, paper: {mean, se, n},
    reference: {...}, diff (paper - reference), diff_se, p_value (two-sided Welch), verdict}``;
    the verdict says which preset is higher where p < `alpha`, else "no difference detected"."""
    if table not in paper.TABLES:
        return []
    groups = per_seed(runs, lambda r: select_eval(run_history(r, score), view),
                      lambda r: belongs_to(r, table), by_variant)
    out = []
    for dataset, variant in order(table, groups):
        cell = groups.get((dataset, variant), {})
        by_size: dict[tuple[int, int, int], dict[str, Any]] = {}
        for budget in cell:
            if budget is not None and not budget.recipe_id:  # the presets' own recipes
                sized = (budget.steps, budget.pretrain_steps, budget.eval_episodes)
                by_size.setdefault(sized, {})[budget.fidelity] = budget
        both = [k for k, v in by_size.items() if {"paper", "reference"} <= set(v)]
        if not both:
            continue
        steps, pretrain, episodes = max(both)
        sides = {}
        for fidelity in ("paper", "reference"):
            values = [v for _, (v, _) in sorted(cell[by_size[(steps, pretrain, episodes)][fidelity]].items())]
            mean, se, n = mean_se(values)
            sides[fidelity] = {"mean": mean, "se": se, "n": n, "values": values}
        diff = sides["paper"]["mean"] - sides["reference"]["mean"]
        ses = [sides[f]["se"] for f in sides]
        diff_se = math.sqrt(sum(e * e for e in ses)) if all(e is not None for e in ses) else None
        p = welch_t_test(sides["paper"]["values"], sides["reference"]["values"])
        if p is None:
            verdict = "inconclusive (fewer than two seeds a side)"
        elif p < alpha:
            verdict = f"{'paper' if diff > 0 else 'reference'} preset higher"
        else:
            verdict = "no difference detected"
        out.append({"table": table, "dataset": dataset, "variant": variant, "steps": steps,
                    "pretrain_steps": pretrain, "eval_episodes": episodes, **sides, "diff": diff,
                    "diff_se": diff_se, "p_value": p, "verdict": verdict})
    return out
