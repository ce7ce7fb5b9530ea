"""The paper's results tables from run records: mu +- SE per cell, significance, verdicts.

Pure numpy / scipy: no web, Ray or MLflow here. Callers hand in plain run records.

**How a table cell is made (Tables 1-3).** Each run record is one *training* seed. Its
evaluation history (one mean episode return per evaluation) is reduced to one number by
`select_eval` (``last``, ``best`` or ``avg_last_3``); the cell is then the mean of those numbers
across seeds with SE = sample std (ddof=1) / sqrt(n). The paper's "mu +- SE over three random
seeds" leaves open which seeds and which iteration; ``docs/fidelity.md`` item 27 explains
our choice.

**Budgets are part of the result.** A record's ``budget`` (fidelity, main steps, pre-training
steps, evaluation episodes) says how much training its number cost. A cell never averages runs of
different budgets: it takes one, by default the largest with at least two seeds (the budgets a
cell holds are listed beside it), and reports it with its fraction of the paper's protocol. A
comparison between cells of different main budgets is not tested, and a verdict on budgets
shorter than the paper's says so.

A run record is a mapping with ``dataset``, ``variant``, ``seed``, ``eval_history`` (list of
floats) and optionally ``normalized_history``, ``time/total_seconds`` (or ``total_seconds``),
``pretrain_steps`` (or ``train.pretrain_steps``), ``budget``, ``dataset_source`` and ``domain``.
"""

from __future__ import annotations

import functools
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


AUTO_BUDGET = "auto"


def budget_key(budget: Mapping[str, Any] | None) -> str:
    """A cell's budget as a string: ``fidelity/main steps/pre-training steps/episodes``."""
    if not budget:
        return "unknown"
    return (f"{budget['fidelity']}/{budget['steps']}/{budget.get('pretrain_steps') or 0}/"
            f"{budget['eval_episodes']}")


def main_budget(key: str) -> str:
    """The budget without its pre-training part: what a view control picks and what makes two
    cells comparable (the baselines never pre-train)."""
    if key == "unknown":
        return key
    fidelity, steps, _, episodes = key.split("/")
    return f"{fidelity}/{steps}/{episodes}"


def _size(key: str) -> tuple[int, int, int]:
    if key == "unknown":
        return (-1, -1, -1)
    _, steps, pretrain, episodes = key.split("/")
    return (int(steps) + int(pretrain), int(episodes), int(pretrain))


@functools.lru_cache(maxsize=None)
def paper_protocol(dataset: str, variant: str) -> tuple[int, int] | None:
    """(training steps, evaluation episodes) of the paper's protocol for this cell: Tables 5-6
    and App. 3 as the paper preset resolves them (Atari at DQN-replay's 500k transitions)."""
    from condt.config import RunConfig
    from condt.presets import resolve

    if dataset not in DATASETS or variant not in VARIANTS:
        return None
    cfg = resolve(RunConfig(dataset=dataset, variant=variant, fidelity="paper"))
    return cfg.train.total_steps, int(cfg.eval.episodes)


def describe_budget(key: str, dataset: str, variant: str) -> dict[str, Any] | None:
    """``{key, fidelity, steps, pretrain_steps, eval_episodes, paper_steps, paper_episodes,
    fraction, short, label}`` for a cell's budget; ``fraction`` = its steps / the paper's."""
    if key == "unknown":
        return None
    fidelity, steps, pretrain, episodes = key.split("/")
    out: dict[str, Any] = {"key": key, "main": main_budget(key), "fidelity": fidelity,
                           "steps": int(steps), "pretrain_steps": int(pretrain),
                           "eval_episodes": int(episodes)}
    total = out["steps"] + out["pretrain_steps"]
    protocol = paper_protocol(dataset, "condt" if variant == "condt_pretrain" else variant)
    label = f"{out['steps']:,}" + (f" + {out['pretrain_steps']:,} pre-train" if out["pretrain_steps"] else "")
    label += f" steps, {out['eval_episodes']} eval episodes"
    if protocol is None:
        out.update(paper_steps=None, paper_episodes=None, fraction=None, short=None, label=label)
        return out
    paper_steps, paper_episodes = protocol
    fraction = total / paper_steps if paper_steps else None
    short = bool(fraction is not None and fraction < 1.0) or out["eval_episodes"] < paper_episodes
    if fraction is not None:
        label += f" ({_percent(fraction)} of the paper's {paper_steps:,} steps)"
    out.update(paper_steps=paper_steps, paper_episodes=paper_episodes, fraction=fraction,
               short=short, label=label)
    return out


def _percent(fraction: float) -> str:
    pct = 100.0 * fraction
    return f"{pct:.0f} %" if pct >= 10 else f"{pct:.2g} %"


Cell = dict[str, dict[int, tuple[float, RunRecord]]]  # budget key -> seed -> (value, record)


def _per_seed(runs: Iterable[RunRecord], value: Callable[[RunRecord], float | None],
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
        cell = out.setdefault((run["dataset"], column(run)), {})
        cell.setdefault(budget_key(run.get("budget")), {})[int(run["seed"])] = (float(v), run)
    return out


PRESETS_SHOWN = ("auto", "paper", "reference")


def fidelity_of(key: str) -> str | None:
    """The preset (fidelity) part of a budget key."""
    return None if key == "unknown" else key.split("/", 1)[0]


def _prefer_paper(key: str) -> tuple[int, int, int, int]:
    """Largest first; between equal sizes the paper preset first."""
    return (*_size(key), int(fidelity_of(key) == "paper"))


def _choose(cell: Cell, selector: str, preset: str = "auto") -> str | None:
    """The budget a cell shows: with `selector` "auto" the largest with 2+ seeds (else the
    largest; the paper preset before the reference one at equal sizes); else the largest whose
    main budget is `selector`. `preset` "paper" or "reference" keeps only that preset's runs."""
    keys = sorted(cell, key=_prefer_paper, reverse=True)
    if preset != "auto":
        keys = [k for k in keys if fidelity_of(k) == preset]
    if selector != AUTO_BUDGET:
        keys = [k for k in keys if main_budget(k) == selector]
        return keys[0] if keys else None
    return next((k for k in keys if len(cell[k]) >= 2), keys[0] if keys else None)


def table_budgets(runs: Iterable[RunRecord], table: str) -> list[dict[str, Any]]:
    """The main budgets present in a table's runs, largest first, with their run counts: the
    choices of a view control."""
    counts: dict[str, int] = {}
    for run in runs:
        if table == "overhead" or _belongs_to(run, table):
            key = main_budget(budget_key(run.get("budget")))
            counts[key] = counts.get(key, 0) + 1
    out = []
    for key, n in counts.items():
        if key == "unknown":
            label = "budget unknown"
        else:
            fidelity, steps, episodes = key.split("/")
            label = f"{int(steps):,} main steps, {episodes} eval episodes ({fidelity})"
        out.append({"key": key, "runs": n, "label": label})
    return sorted(out, key=lambda b: _main_size(b["key"]), reverse=True)


def _main_size(key: str) -> tuple[int, int]:
    if key == "unknown":
        return (-1, -1)
    _, steps, episodes = key.split("/")
    return (int(steps), int(episodes))


def _row(table: str, dataset: str, variant: str, cell: Cell, selector: str,
         paper_mean: float | None, paper_se: float | None, in_paper: bool,
         preset: str = "auto") -> Row:
    chosen = _choose(cell, selector, preset)
    ordered = sorted(cell.get(chosen, {}).items()) if chosen is not None else []
    values = [v for _, (v, _) in ordered]
    mean, se, n = mean_se(values)
    sources = sorted({str(r["dataset_source"]) for _, (_, r) in ordered if r.get("dataset_source")})
    others = [{"budget": describe_budget(k, dataset, variant), "n": len(cell[k])}
              for k in sorted(cell, key=_size, reverse=True) if k != chosen]
    return {"table": table, "dataset": dataset, "variant": variant, "mean": mean, "se": se, "n": n,
            "paper_mean": paper_mean, "paper_se": paper_se, "p_vs_dt": None, "in_paper": in_paper,
            "seeds": [s for s, _ in ordered], "values": values, "sources": sources,
            "budget": describe_budget(chosen, dataset, variant) if chosen else None,
            "other_budgets": others, "fidelity": fidelity_of(chosen) if chosen else None,
            "target_returns": sorted({float(r["target_return"]) for _, (_, r) in ordered
                                      if r.get("target_return") is not None}),
            "state_information": state_information([r for _, (_, r) in ordered])}


def state_information(runs: Sequence[RunRecord]) -> dict[str, Any] | None:
    """A cell's state-information probe (``state_r2_history`` of its runs): the mean over seeds of
    the held-out state R² at initialisation, after pre-training and last, how many seeds lost
    most of it (`condt.probes.LOST_SHARE`), and in words where most of the seeds did."""
    from condt.probes import state_information_summary

    per_run = [state_information_summary(r.get("state_r2_history") or [], int(r.get("pretrain_steps") or 0))
               for r in runs]
    per_run = [s for s in per_run if s["initial"] is not None]
    if not per_run:
        return None

    def avg(key: str) -> float | None:
        return mean_se([s[key] for s in per_run])[0]

    lost = [s for s in per_run if s["lost"]]
    where = "pre-training" if sum(s["lost"] == "pretrain" for s in lost) * 2 >= len(lost) else "training"
    out = {"initial": avg("initial"), "after_pretrain": avg("after_pretrain"), "last": avg("last"),
           "n": len(per_run), "lost": len(lost), "message": None}
    if len(lost) * 2 > len(per_run):
        after = out["after_pretrain"] if where == "pre-training" else out["last"]
        out["message"] = (f"state information lost in {where} ({len(lost)} of {len(per_run)} seeds; "
                          f"state R² {out['initial']:.2f} → {after:.2f})")
    return out


def comparable(a: Row | None, b: Row | None) -> bool:
    """Two cells compare when their runs had the same main budget (or one is unknown to both)."""
    ka = (a or {}).get("budget") or {}
    kb = (b or {}).get("budget") or {}
    return ka.get("main") == kb.get("main")


def _order(table: str, cells: Iterable[tuple[str, str]]) -> list[tuple[str, str]]:
    """The paper's cells in its order, then extra cells sorted (by dataset, then variant)."""
    columns = paper.table_variants(table)
    known = [(d, v) for d in paper.table_datasets(table) for v in columns]
    rank = {v: i for i, v in enumerate(VARIANTS + ("condt_pretrain",))}
    extra = sorted(set(cells) - set(known), key=lambda c: (c[0], rank.get(c[1], 99), c[1]))
    return known + extra


def aggregate_table(runs: Iterable[RunRecord], table: str, view: View = "last",
                    score: Score = "return", budget: str = AUTO_BUDGET,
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
    `main_budget` key) and ``other_budgets`` (the cell's other budgets with their seed counts),
    ``fidelity`` (the preset of those runs: `preset` "paper" or "reference" keeps one, "auto"
    takes the chosen budget's), ``target_returns`` (the g_1 those runs were evaluated with) and
    ``state_information`` (`state_information` of those runs).
    ``p_vs_dt`` is None between cells of different main budgets.
    ``table="overhead"`` gives `overhead_table` (Table 7).
    """
    if table == "overhead":
        return overhead_table(runs, budget)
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
        rows.append(_row(table, dataset, variant, groups.get((dataset, variant), {}), budget,
                         p_mean, p_se, in_paper, preset))
    dt_rows = {r["dataset"]: r for r in rows if r["variant"] == "dt"}
    for r in rows:
        dt = dt_rows.get(r["dataset"])
        if r["variant"] != "dt" and dt is not None and comparable(r, dt):
            r["p_vs_dt"] = welch_t_test(r["values"], dt["values"])
    return rows


def _seed_curves(runs: Iterable[RunRecord], table: str, key: str,
                 points: Callable[[RunRecord], Iterable[tuple[Any, Any]]], budget: str, preset: str
                 ) -> list[tuple[str, str, str, int, list[int], list[tuple[Any, Any, int]]]]:
    """Per cell with runs that have `key`: (dataset, variant, chosen budget, seeds, steps, μ ± SE
    per step) over the (step, value) `points` of its runs, at the steps every seed has."""
    groups = _per_seed(runs, lambda r: 0.0 if r.get(key) else None,
                       lambda r: _belongs_to(r, table), lambda r: str(r["variant"]))
    out = []
    for dataset, variant in _order(table, groups):
        cell = groups.get((dataset, variant))
        chosen = _choose(cell, budget, preset) if cell else None
        if chosen is None:
            continue
        seeds = cell[chosen]
        per_step: dict[int, list[float]] = {}
        for _, record in seeds.values():
            for step, v in points(record):
                if v is not None and math.isfinite(float(v)):
                    per_step.setdefault(int(step), []).append(float(v))
        steps = sorted(s for s, vs in per_step.items() if len(vs) == len(seeds))
        out.append((dataset, variant, chosen, len(seeds), steps, [mean_se(per_step[s]) for s in steps]))
    return out


def learning_curves(runs: Iterable[RunRecord], table: str, score: Score = "return",
                    budget: str = AUTO_BUDGET, preset: str = "auto") -> list[dict[str, Any]]:
    """``[{dataset, variants: [{variant, budget, steps, mean, se, n}]}]``: each cell's evaluation
    over main steps (its runs' ``eval_steps``), mean and SE over seeds at each step all of them
    evaluated, from the same runs as the table's cell (budget chosen as there). Datasets without
    runs are left out."""
    if table not in paper.TABLES:
        raise ValueError(f"learning curves are for the result tables: {', '.join(paper.TABLES)}")
    out: dict[str, list[dict[str, Any]]] = {}
    for dataset, variant, chosen, n, steps, ms in _seed_curves(
            runs, table, "eval_steps", lambda r: zip(r["eval_steps"], _run_history(r, score), strict=False),
            budget, preset):
        out.setdefault(dataset, []).append({
            "variant": variant, "budget": describe_budget(chosen, dataset, variant), "steps": steps,
            "mean": [m for m, _, _ in ms], "se": [e for _, e, _ in ms], "n": n})
    return [{"dataset": d, "variants": v} for d, v in out.items()]


def _total_minutes(run: RunRecord) -> float | None:
    seconds = run.get("time/total_seconds", run.get("total_seconds"))
    return None if seconds is None else float(seconds) / 60.0


def overhead_column(run: RunRecord) -> str:
    """Table 7's column for a run: pre-trained ConDT is ``condt_pretrain``, the rest their variant."""
    variant = str(run["variant"])
    pretrain = run.get("pretrain_steps", run.get("train.pretrain_steps")) or 0
    return "condt_pretrain" if variant == "condt" and int(pretrain) > 0 else variant


def overhead_table(runs: Iterable[RunRecord], budget: str = AUTO_BUDGET) -> list[Row]:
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
        row = _row("overhead", dataset, column, groups.get((dataset, column), {}), budget,
                   None if cell is None else cell.mean, None, cell is not None)
        paper_row = paper.OVERHEAD.get(dataset)
        row["paper_gain_pct"] = None if paper_row is None else paper_row.gain_pct(column)
        rows.append(row)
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
        same_budget = comparable(a, b)
        if diff is None:
            verdict = "no data"
        elif not same_budget:  # different training budgets: no fair comparison
            verdict, diff = "inconclusive", None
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
        budgets = [((r or {}).get("budget") or {}) for r in (a, b)]
        short = any(b_.get("short") for b_ in budgets)
        if na and nb and not same_budget:
            text += " (the two cells were trained on different budgets: pick one above)"
        elif short and na and nb:
            fraction = budgets[0].get("fraction")
            text += (" — short budget" + (f" ({_percent(fraction)} of the paper's steps)"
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
    groups = _per_seed(runs, lambda r: select_eval(_run_history(r, score), view),
                       lambda r: _belongs_to(r, table), lambda r: str(r["variant"]))
    out = []
    for dataset, variant in _order(table, groups):
        cell = groups.get((dataset, variant), {})
        by_size: dict[str, dict[str, str]] = {}
        for key in cell:
            if key != "unknown":
                by_size.setdefault(key.split("/", 1)[1], {})[fidelity_of(key)] = key
        both = [k for k, v in by_size.items() if {"paper", "reference"} <= set(v)]
        if not both:
            continue
        size = max(both, key=lambda k: tuple(int(x) for x in k.split("/")))
        sides = {}
        for fidelity in ("paper", "reference"):
            values = [v for _, (v, _) in sorted(cell[by_size[size][fidelity]].items())]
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
        steps, pretrain, episodes = (int(x) for x in size.split("/"))
        out.append({"table": table, "dataset": dataset, "variant": variant, "steps": steps,
                    "pretrain_steps": pretrain, "eval_episodes": episodes, **sides, "diff": diff,
                    "diff_se": diff_se, "p_value": p, "verdict": verdict})
    return out


def probe_curves(runs: Iterable[RunRecord], table: str, budget: str = AUTO_BUDGET,
                 preset: str = "auto") -> list[dict[str, Any]]:
    """``[{dataset, variants: [{variant, fidelity, steps, mean, se, n}]}]``: each cell's
    state-information probe (``state_r2_history``: [(step, R²)], steps counted from the start,
    pre-training included) as mean ± SE over seeds at the steps every seed measured, from the
    same runs as the table's cell."""
    if table not in paper.TABLES:
        return []
    out: dict[str, list[dict[str, Any]]] = {}
    for dataset, variant, chosen, n, steps, ms in _seed_curves(
            runs, table, "state_r2_history", lambda r: r["state_r2_history"], budget, preset):
        out.setdefault(dataset, []).append({
            "variant": variant, "fidelity": fidelity_of(chosen), "steps": steps,
            "mean": [m for m, _, _ in ms], "se": [e for _, e, _ in ms], "n": n,
            "pretrain_steps": 0 if chosen == "unknown" else _size(chosen)[2]})
    return [{"dataset": d, "variants": v} for d, v in out.items()]
