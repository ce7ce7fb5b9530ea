"""Curves over training steps: a cell's learning curve and its state-information probe, as
μ ± SE over the seeds of the same runs the table's cell averages."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from typing import Any

from condt import paper
from condt.records import Budget, RunRecord
from condt.tables.budgets import AUTO_BUDGET, Selector, choose, describe_budget, fidelity_of
from condt.tables.cells import belongs_to, by_variant, order, per_seed, run_history
from condt.tables.statistics import Score, mean_se


def _seed_curves(runs: Iterable[RunRecord], table: str, has: Callable[[RunRecord], bool],
                 points: Callable[[RunRecord], Iterable[tuple[Any, Any]]], budget: Selector, preset: str
                 ) -> list[tuple[str, str, Budget | None, int, list[int], list[tuple[Any, Any, int]]]]:
    """Per cell with runs that `has` points: (dataset, variant, chosen budget, seeds, steps,
    μ ± SE per step) over the (step, value) `points` of its runs, at the steps every seed has."""
    groups = per_seed(runs, lambda r: 0.0 if has(r) else None,
                      lambda r: belongs_to(r, table), by_variant)
    out = []
    for dataset, variant in order(table, groups):
        cell = groups.get((dataset, variant))
        picked = choose(cell, budget, preset) if cell else ()
        if not picked:
            continue
        seeds = cell[picked[0]]
        per_step: dict[int, list[float]] = {}
        for _, record in seeds.values():
            for step, v in points(record):
                if v is not None and math.isfinite(float(v)):
                    per_step.setdefault(int(step), []).append(float(v))
        steps = sorted(s for s, vs in per_step.items() if len(vs) == len(seeds))
        out.append((dataset, variant, picked[0], len(seeds), steps, [mean_se(per_step[s]) for s in steps]))
    return out


def learning_curves(runs: Iterable[RunRecord], table: str, score: Score = "return",
                    budget: Selector = AUTO_BUDGET, preset: str = "auto") -> list[dict[str, Any]]:
    """``[{dataset, variants: [{variant, budget, steps, mean, se, n}]}]``: each cell's evaluation
    over main steps (its runs' ``eval_steps``), mean and SE over seeds at each step all of them
    evaluated, from the same runs as the table's cell (budget chosen as there). Datasets without
    runs are left out."""
    if table not in paper.TABLES:
        raise ValueError(f"learning curves are for the result tables: {', '.join(paper.TABLES)}")
    out: dict[str, list[dict[str, Any]]] = {}
    for dataset, variant, chosen, n, steps, ms in _seed_curves(
            runs, table, lambda r: bool(r.eval_steps),
            lambda r: zip(r.eval_steps, run_history(r, score), strict=False), budget, preset):
        out.setdefault(dataset, []).append({
            "variant": variant, "budget": describe_budget(chosen, dataset, variant), "steps": steps,
            "mean": [m for m, _, _ in ms], "se": [e for _, e, _ in ms], "n": n})
    return [{"dataset": d, "variants": v} for d, v in out.items()]


def probe_curves(runs: Iterable[RunRecord], table: str, budget: Selector = AUTO_BUDGET,
                 preset: str = "auto") -> list[dict[str, Any]]:
    """``[{dataset, variants: [{variant, fidelity, steps, mean, se, n}]}]``: each cell's
    state-information probe (``state_r2_history``: [(step, R²)], steps counted from the start,
    pre-training included) as mean ± SE over seeds at the steps every seed measured, from the
    same runs as the table's cell."""
    if table not in paper.TABLES:
        return []
    out: dict[str, list[dict[str, Any]]] = {}
    for dataset, variant, chosen, n, steps, ms in _seed_curves(
            runs, table, lambda r: bool(r.state_r2_history), lambda r: r.state_r2_history, budget, preset):
        out.setdefault(dataset, []).append({
            "variant": variant, "fidelity": fidelity_of(chosen), "steps": steps,
            "mean": [m for m, _, _ in ms], "se": [e for _, e, _ in ms], "n": n,
            "pretrain_steps": 0 if chosen is None else chosen.pretrain_steps})
    return [{"dataset": d, "variants": v} for d, v in out.items()]
