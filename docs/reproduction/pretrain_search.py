"""The pre-training learning-rate search of docs/reproduction.md as a table, from a running
service's API: per configuration (its `params`), each seed's last return, their mean ± SE, and
the state probe's readers at three points (initialisation, the end of pre-training, the last
evaluation), each the mean over seeds with the seeds' bootstrap intervals' widest span.

    .venv/bin/python docs/reproduction/pretrain_search.py --url http://127.0.0.1:8765 \\
        --sweep 15 --sweep 17 [--baseline 14] [--ablation 12]

`--sweep`: search sweeps (their runs grouped by `params`); `--baseline` and `--ablation`: plain
sweeps, one row each. Runs that did not succeed are left out and counted.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import urllib.request
from collections import defaultdict
from typing import Any

READERS = ("post_linear", "post_knn", "pre_linear", "pre_knn")


def get(base: str, path: str) -> Any:
    with urllib.request.urlopen(base.rstrip("/") + path, timeout=60) as r:
        return json.load(r)


def _at(points: list[dict], step: int | None) -> float | None:
    """The value at `step` (None: the last point)."""
    if not points:
        return None
    points = sorted(points, key=lambda p: p["step"])
    if step is None:
        return points[-1]["value"]
    return next((p["value"] for p in points if p["step"] == step), None)


def run_row(base: str, run: dict) -> dict[str, Any]:
    """One run's last return and its probe readers (value, lo, hi) at init, after pre-training
    and last."""
    metrics = get(base, f"/api/runs/{run['id']}/metrics")
    pre = run["config"]["train"].get("pretrain_steps") or 0
    points = {"init": 0, "pretrained": pre if pre else None, "last": None}
    probe = {}
    for reader in READERS:
        name = f"probe/state_r2/{reader}"
        for where, step in points.items():
            if where == "pretrained" and not pre:
                continue
            probe[(reader, where)] = tuple(_at(metrics.get(name + suffix, []), step)
                                           for suffix in ("", "_lo", "_hi"))
    return {"seed": run["seed"], "return": _at(metrics.get("eval/return_mean", []), None),
            "probe": probe}


def rows_of(base: str, sweep_id: int, group_by_params: bool) -> tuple[dict[str, list[dict]], int]:
    sweep = get(base, f"/api/sweeps/{sweep_id}")
    groups: dict[str, list[dict]] = defaultdict(list)
    skipped = 0
    for run in sweep["runs"]:
        if run["status"] != "succeeded":
            skipped += 1
            continue
        key = json.dumps(run.get("params") or {}, sort_keys=True) if group_by_params else sweep["name"]
        groups[key].append(run_row(base, get(base, f"/api/runs/{run['id']}")))
    return groups, skipped


def _mean_se(xs: list[float]) -> str:
    if not xs:
        return "–"
    m = statistics.fmean(xs)
    if len(xs) < 2:
        return f"{m:,.0f}"
    return f"{m:,.0f} ± {statistics.stdev(xs) / math.sqrt(len(xs)):,.0f}"


def _reader(rows: list[dict], reader: str, where: str) -> str:
    vals = [r["probe"].get((reader, where)) for r in rows]
    vals = [v for v in vals if v and v[0] is not None]
    if not vals:
        return "–"
    m = statistics.fmean(v[0] for v in vals)
    lo = min(v[1] for v in vals if v[1] is not None) if any(v[1] is not None for v in vals) else None
    hi = max(v[2] for v in vals if v[2] is not None) if any(v[2] is not None for v in vals) else None
    return f"{m:.2f}" + (f" [{lo:.2f}, {hi:.2f}]" if lo is not None and hi is not None else "")


def _welch(a: list[float], b: list[float] | None) -> str:
    """Two-sided Welch p of `a` against the baseline's returns `b`."""
    from scipy import stats

    if not b or len(a) < 2 or len(b) < 2 or a is b:
        return "–"
    return f"{stats.ttest_ind(a, b, equal_var=False).pvalue:.2g}"


def table(labelled: list[tuple[str, list[dict]]], baseline: list[float] | None = None) -> str:
    head = ("| configuration | seeds | returns | μ ± SE | p vs the baseline | post-LN linear: init → "
            "pre-trained → last | post-LN kNN, last | pre-LN linear, last | pre-LN kNN: pre-trained → last |")
    out = [head, "|" + "---|" * 9]
    for label, rows in labelled:
        rows = sorted(rows, key=lambda r: r["seed"])
        rets = [r["return"] for r in rows if r["return"] is not None]
        lin = " → ".join(_reader(rows, "post_linear", w) for w in ("init", "pretrained", "last")
                         if any((("post_linear", w) in r["probe"]) for r in rows))
        knn_pre = " → ".join(_reader(rows, "pre_knn", w) for w in ("pretrained", "last")
                             if any((("pre_knn", w) in r["probe"]) for r in rows))
        p = "baseline" if rets == baseline else _welch(rets, baseline)
        out.append(f"| {label} | {len(rows)} | {' / '.join(f'{x:,.0f}' for x in rets)} | {_mean_se(rets)} "
                   f"| {p} | {lin} | {_reader(rows, 'post_knn', 'last')} "
                   f"| {_reader(rows, 'pre_linear', 'last')} | {knn_pre} |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--url", default="http://127.0.0.1:8000")
    ap.add_argument("--sweep", type=int, action="append", default=[], help="a search sweep")
    ap.add_argument("--baseline", type=int, action="append", default=[], help="a plain sweep (one row)")
    ap.add_argument("--ablation", type=int, action="append", default=[], help="a plain sweep (one row)")
    args = ap.parse_args(argv)
    merged: dict[str, list[dict]] = defaultdict(list)
    skipped = 0
    for sweep_id in args.sweep:
        groups, n = rows_of(args.url, sweep_id, True)
        skipped += n
        for key, rows in groups.items():
            merged[key] += rows
    labelled = [(", ".join(f"`{k}` = {v:g}" for k, v in json.loads(key).items()), rows)
                for key, rows in sorted(merged.items(), key=lambda kv: sorted(json.loads(kv[0]).values()))]
    base_rows: list[dict] = []
    for sweep_id in args.baseline + args.ablation:
        groups, n = rows_of(args.url, sweep_id, False)
        skipped += n
        labelled += [(name, rows) for name, rows in groups.items()]
        if sweep_id in args.baseline:
            base_rows += [r for rows in groups.values() for r in rows]
    baseline = [r["return"] for r in sorted(base_rows, key=lambda r: r["seed"])] or None
    print(table(labelled, baseline))
    searched = [r for key in merged for r in merged[key]]
    pairs = [(r["probe"].get(("post_linear", "pretrained"), (None,))[0], r["return"]) for r in searched]
    pairs = [(x, y) for x, y in pairs if x is not None and y is not None]
    if len(pairs) > 3:
        from scipy import stats

        rho = stats.spearmanr([x for x, _ in pairs], [y for _, y in pairs])
        print(f"\nOver the search's {len(pairs)} runs, the post-LN linear R² after pre-training against the "
              f"last return: Spearman ρ = {rho.statistic:.2f} (p = {rho.pvalue:.2g}).")
    if skipped:
        print(f"\n({skipped} runs that did not succeed are left out.)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
