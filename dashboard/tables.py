"""Presentation of the service's results: pivot rows into the paper's dataset x variant grid,
format numbers, and describe where the data came from. No aggregation happens here: every mean,
SE, p-value and verdict arrives computed by `service.results.results_table` (`condt.tables`).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from condt import mlflow_names as names
from condt import paper
from condt.config import VARIANT_LABELS, VARIANTS
from condt.data.catalog import DATASETS

COLUMN_LABELS = {**VARIANT_LABELS, **paper.OVERHEAD_LABELS}
VIEW_LABELS = {"last": "last evaluation", "best": "best evaluation",
               "avg_last_3": "average of the last 3 evaluations"}
SCORE_LABELS = {"return": "return", "normalized": "normalised score (D4RL ×100)"}
NORMALISABLE = ("gym", "adroit")
# the latest metrics a sweep's run table shows, and their short labels
LIVE_METRICS = ((names.EVAL_RETURN, "return"), (names.EVAL_NORMALIZED, "normalised"), (names.LOSS_DT, "L_DT"),
                (names.LOSS_CONTRASTIVE, "L_con"), (names.SIMILARITY_POSITIVE, "sim+"),
                (names.SIMILARITY_NEGATIVE, "sim−"))

# What each `dataset_source` prefix means next to the paper's numbers.
SOURCE_KINDS = {
    "d4rl": ("D4RL", "the paper's data (D4RL HDF5)"),
    "dqn-replay": ("DQN-replay", "the paper's Atari data (DQN-replay, 1 %)"),
    "minari": ("Minari", "re-collected by Farama in MuJoCo v5 / gymnasium-robotics: not D4RL"),
    "imported": ("imported", "imported from a file on this machine"),
    "generated": ("generated", "generated on this machine by a behaviour policy: not the paper's data"),
    "test": ("test", "a tiny test fixture"),
}
PAPER_DATA = {"gym": "D4RL", "atari": "DQN-replay (1 %)", "adroit": "D4RL (75 % cloned + 25 % expert)",
              "overhead": "D4RL / DQN-replay"}


def fmt(value: float | None, digits: int = 3) -> str:
    """A number the way the paper prints it: 2097, 38.9, 13.6, 0.07 (about 3-4 significant)."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "–"
    a = abs(value)
    if a >= 1000:
        return f"{value:.0f}"
    if a >= 100:
        return f"{value:.1f}" if digits > 3 else f"{value:.0f}"
    if a >= 10:
        return f"{value:.1f}"
    if a >= 1:
        return f"{value:.2f}"
    if a == 0:
        return "0"
    return f"{value:.2g}"


def fmt_p(p: float | None) -> str:
    if p is None:
        return "–"
    return "< 0.001" if p < 0.001 else f"{p:.3f}"


def source_kind(source: str) -> str:
    return source.split(":", 1)[0] if ":" in source else source


def describe_source(source: str) -> dict[str, str]:
    kind = source_kind(source)
    short, meaning = SOURCE_KINDS.get(kind, (kind or "unknown", "unknown provenance"))
    return {"source": source, "kind": kind, "short": short, "meaning": meaning}


def provenance(sources: Mapping[str, Sequence[str]]) -> dict[str, Any]:
    """Per dataset: its sources described; overall: which kinds appear and whether any dataset's
    cells pool runs on different data (never comparable)."""
    per_dataset = {d: [describe_source(s) for s in sorted(set(ss))] for d, ss in sources.items()}
    kinds = sorted({s["kind"] for ss in per_dataset.values() for s in ss})
    mixed = sorted(d for d, ss in per_dataset.items() if len({s["kind"] for s in ss}) > 1)
    return {"per_dataset": per_dataset, "kinds": [describe_source(k + ":")["short"] for k in kinds],
            "kind_meanings": [SOURCE_KINDS.get(k, (k, "unknown provenance")) for k in kinds],
            "mixed": mixed, "not_paper_data": any(k not in ("d4rl", "dqn-replay") for k in kinds)}


def _columns(table: str, rows: Iterable[Mapping[str, Any]]) -> list[str]:
    """The paper's columns of the table, then any other variant that has runs."""
    base = list(paper.table_variants(table))
    rank = {v: i for i, v in enumerate(VARIANTS + ("condt_pretrain",))}
    extra = sorted({r["variant"] for r in rows if r["variant"] not in base and r.get("n")},
                   key=lambda v: rank.get(v, 99))
    return base + extra


def _best(cells: Mapping[str, Mapping[str, Any]], key: str, lowest: bool = False) -> str | None:
    candidates = [(c[key], v) for v, c in cells.items() if c.get(key) is not None]
    if len(candidates) < 2:
        return None
    return (min if lowest else max)(candidates)[1]


def pivot(result: Mapping[str, Any]) -> dict[str, Any]:
    """`results_table` output as a grid: ``columns`` (variants) and ``rows`` (one per dataset,
    paper's order first) with ``cells[variant]`` = the service's row, and the best of ours and of
    the paper's per row (highest return; Table 7: nothing is "best", it is a cost)."""
    table = result["table"]
    rows = list(result.get("rows") or [])
    columns = _columns(table, rows)
    grid: dict[str, dict[str, Any]] = {}
    for r in rows:
        grid.setdefault(r["dataset"], {})[r["variant"]] = r
    sources = result.get("sources") or {}
    prov = provenance(sources)
    out_rows = []
    for dataset, cells in grid.items():
        ours = {v: c for v, c in cells.items() if c.get("n") and c.get("mean") is not None}
        best = (None if table == "overhead"
                else _best({v: {"mean": c["mean"]} for v, c in ours.items()}, "mean"))
        best_paper = None if table == "overhead" else _best(cells, "paper_mean")
        out_rows.append({
            "dataset": dataset, "cells": cells, "best": best, "best_paper": best_paper,
            "in_paper": dataset in paper.table_datasets(table),
            "n_runs": sum(int(c.get("n") or 0) for c in cells.values()),
            "sources": prov["per_dataset"].get(dataset, []),
            "domain": DATASETS[dataset].domain if dataset in DATASETS else None,
            "gain": {v: c for v, c in cells.items() if "gain_pct" in c},
        })
    return {"table": table, "columns": columns, "labels": {c: COLUMN_LABELS.get(c, c) for c in columns},
            "rows": out_rows, "provenance": prov, "paper_data": PAPER_DATA.get(table, ""),
            "has_runs": any(r["n_runs"] for r in out_rows)}


VERDICT_CLASSES = {"reproduced": "ok", "not reproduced": "bad", "inconclusive": "warn", "no data": "none"}


def verdict_rows(verdicts: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    out = []
    for v in verdicts:
        out.append({**v, "css": VERDICT_CLASSES.get(v["verdict"], "none"),
                    "claim": f"{COLUMN_LABELS.get(v['better'], v['better'])} > "
                             f"{COLUMN_LABELS.get(v['than'], v['than'])} on {v['dataset']}"})
    return out


def verdict_counts(verdicts: Sequence[Mapping[str, Any]]) -> dict[str, int]:
    counts = {k: 0 for k in VERDICT_CLASSES}
    for v in verdicts:
        counts[v["verdict"]] = counts.get(v["verdict"], 0) + 1
    return counts
