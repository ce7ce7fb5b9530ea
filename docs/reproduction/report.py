"""The numbers and figures of docs/reproduction.md, read from a running service.

    .venv/bin/python docs/reproduction/report.py --sweep 1 --sweep 2 --out docs/reproduction/3pct \
        [--env hopper] [--budget 1000/10] [--url http://127.0.0.1:8000]

Reads the sweeps' runs through the API (one sweep: `sweep_id`; several: every finished run of
the service at the budget, `--budget STEPS/EPISODES`, or, without it, each cell's largest) and
writes into `--out`, for the datasets of `--env` (default: every Gym dataset the runs have):
Table 1 as the API exports it (without `--env`: Markdown, raw and normalised, one file per preset),
the paper-vs-reference comparison, the claims' verdicts, the state-information probe per cell and
the timings as JSON (`summary-<env or gym>.json`); the same as the Markdown tables of
docs/reproduction.md (`block-<env or gym>.md`: the returns per seed, the normalised table, the
"ConDT > DT" count and mean gain beside the paper's on the same datasets, the probe's readers per
cell); and the results page's learning-curve and probe figures as PNGs, exported by plotly
itself (`Plotly.toImage`) in headless Debian chromium from the page a user sees.
"""

from __future__ import annotations

import argparse
import base64
import json
import statistics
import urllib.request
from datetime import datetime
from pathlib import Path

HERE = Path(__file__).resolve().parent
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]
ROW_KEYS = ("dataset", "variant", "fidelity", "mean", "se", "n", "p_vs_dt", "paper_mean", "paper_se",
            "values", "state_information")


def get(base: str, path: str, raw: bool = False):
    with urllib.request.urlopen(base + path, timeout=120) as resp:
        body = resp.read()
    return body.decode() if raw else json.loads(body)


def _t(iso: str) -> datetime:
    return datetime.fromisoformat(iso)


def timings(sweep: dict) -> dict:
    runs = sweep["runs"]
    started = [_t(r["started_at"]) for r in runs if r["started_at"]]
    ended = [_t(r["finished_at"]) for r in runs if r["finished_at"]]
    per_run = [(_t(r["finished_at"]) - _t(r["started_at"])).total_seconds() for r in runs
               if r["started_at"] and r["finished_at"] and r["status"] == "succeeded"]
    return {"submitted": sweep["created_at"],
            "first_start": min(started).isoformat() if started else None,
            "last_end": max(ended).isoformat() if ended else None,
            "wall_seconds": (round((max(ended) - _t(sweep["created_at"])).total_seconds(), 1)
                             if ended else None),
            "run_seconds_median": round(statistics.median(per_run), 1) if per_run else None,
            "run_seconds_sum": round(sum(per_run), 1), "runs": len(runs), "statuses": sweep["counts"]}


def export_figures(base: str, query: str, section: str, prefix: str, suffix: str, out: Path,
                   datasets: set[str]) -> list[str]:
    """The figures of `datasets` in one section of the results page (`#learning-curves`,
    `#probe-curves`)."""
    from playwright.sync_api import sync_playwright

    written = []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        page.goto(f"{base}/results/gym?{query}")
        page.wait_for_selector(f"{section} [data-figure] svg.main-svg")
        ids = page.eval_on_selector_all(f"{section} [data-figure]", "els => els.map(e => e.id)")
        for fig_id in ids:
            if fig_id.removeprefix("fig-curve-").removeprefix("fig-probe-").removeprefix(
                    "paper-").removeprefix("reference-").removeprefix("both-") not in datasets:
                continue
            url = page.evaluate("id => Plotly.toImage(document.getElementById(id), "
                                "{format: 'png', width: 900, height: 440, scale: 1})", fig_id)
            name = f"{prefix}{fig_id.removeprefix('fig-curve-').removeprefix('fig-probe-')}{suffix}.png"
            (out / name).write_bytes(base64.b64decode(url.split(",", 1)[1]))
            written.append(name)
        browser.close()
    return written


ENVS = ("hopper", "halfcheetah", "walker2d")
QUALITIES = ("medium", "medium-replay", "medium-expert")
PROBE_READERS = ("pre_linear", "pre_knn", "post_linear", "post_knn")


def dataset_order(dataset: str) -> tuple[int, int]:
    """One environment's block together, its datasets in the paper's column order."""
    env, _, quality = dataset.partition("-")
    return (ENVS.index(env) if env in ENVS else len(ENVS),
            QUALITIES.index(quality) if quality in QUALITIES else len(QUALITIES))


def _num(x: float | None, digits: int = 0) -> str:
    return "–" if x is None else f"{x:,.{digits}f}"


def probe_cells(base: str, sweeps: list[dict], datasets: set[str],
                budget: str | None) -> dict[tuple[str, str, str], dict]:
    """Per (dataset, variant, preset): the mean over seeds of each reader's first and last R²
    (`probe/state_r2/<reader>` from the runs' MLflow histories), and the seeds counted; of the
    runs the tables count: at `budget` ("STEPS/EPISODES"; None: any), on the preset's recipe."""
    from condt.config import RunConfig
    from condt.records import Budget

    cells: dict[tuple[str, str, str], list[dict]] = {}
    for sweep in sweeps:
        for run in sweep["runs"]:
            if run["status"] != "succeeded" or run["dataset"] not in datasets:
                continue
            cfg = RunConfig.model_validate(get(base, f"/api/runs/{run['id']}")["config"])  # as resolved
            main = Budget.of(cfg, sweep["config"]).main
            if main.recipe_id or (budget and f"{main.steps}/{main.eval_episodes}" != budget):
                continue
            metrics = get(base, f"/api/runs/{run['id']}/metrics")
            row = {}
            for reader in PROBE_READERS:
                points = sorted(metrics.get(f"probe/state_r2/{reader}") or [], key=lambda p: p["step"])
                if points:
                    row[reader] = (points[0]["value"], points[-1]["value"])
            cells.setdefault((run["dataset"], run["variant"], run.get("fidelity") or sweep["fidelity"]),
                             []).append(row)
    out = {}
    for key, rows in cells.items():
        out[key] = {"seeds": len(rows)}
        for reader in PROBE_READERS:
            have = [r[reader] for r in rows if reader in r]
            if have:
                out[key][reader] = [statistics.mean(x[0] for x in have), statistics.mean(x[1] for x in have)]
    return out


def block_markdown(summary: dict, normalized: dict[str, list[dict]], probes: dict) -> str:
    """docs/reproduction.md's tables for these runs: returns per seed, normalised scores, the
    "ConDT > DT" count and mean gain beside the paper's own on the same datasets, the probe."""
    from condt import paper
    from condt.config import VARIANT_LABELS, VARIANTS

    presets = sorted(summary["presets"], key=lambda f: f != "paper")
    cell = {(r["dataset"], r["variant"], f): r for f in presets for r in summary["presets"][f]["rows"]}
    norm = {(r["dataset"], r["variant"], f): r for f, rows in normalized.items() for r in rows if r["n"]}
    datasets = sorted({d for d, _, _ in cell}, key=dataset_order)
    key = lambda c: (dataset_order(c[0]), presets.index(c[2]), VARIANTS.index(c[1]))  # noqa: E731
    out = ["**Return** (μ ± SE over seeds; two-sided Welch p against DT; the paper's Table 1 beside):", "",
           "| Dataset | Variant | preset | ours | seeds | p vs DT | paper |",
           "|---|---|---|---:|---|---:|---:|"]
    for d, v, f in sorted(cell, key=key):
        r = cell[(d, v, f)]
        paper_cell = (f"{r['paper_mean']:,.0f} ± {r['paper_se']:.1f}"
                      if r.get("paper_mean") is not None and f == "paper" else "")
        out.append(f"| {d} | {VARIANT_LABELS[v]} | {f} | {_num(r['mean'])} ± {_num(r['se'])} | "
                   + " / ".join(_num(x) for x in r["values"])
                   + f" | {'' if r['p_vs_dt'] is None else format(r['p_vs_dt'], '.2g')} | {paper_cell} |")
    extra = [(v, f) for f in presets if f != "paper" for v in VARIANTS
             if any((d, v, f) in norm for d in datasets)]
    out += ["", "**Normalised** (D4RL × 100):", "",
            "| Dataset | " + " | ".join(VARIANT_LABELS[v] for v in VARIANTS)
            + "".join(f" | {VARIANT_LABELS[v]} ({f})" for v, f in extra) + " | paper DT | paper ConDT |",
            "|---|" + "---:|" * (len(VARIANTS) + len(extra) + 2)]
    for d in datasets:
        vals = [norm.get((d, v, "paper")) for v in VARIANTS] + [norm.get((d, v, f)) for v, f in extra]
        ref = {v: norm.get((d, v, "paper"), {}).get("paper_mean") for v in ("dt", "condt")}
        out.append(f"| {d} | " + " | ".join("–" if c is None else f"{c['mean']:.1f}" for c in vals)
                   + f" | {_num(ref['dt'], 1)} | {_num(ref['condt'], 1)} |")
    out += ["", "**ConDT against DT (paper preset)**, the paper's \"8 of 9\" and its average gain "
            "(the mean over datasets of (ConDT − DT) / DT, on returns):", ""]
    for f in presets:
        gains, wins, used = [], 0, []
        for d in datasets:
            c, t = cell.get((d, "condt", f)), cell.get((d, "dt", "paper"))
            if c and t and t["mean"]:
                used.append(d)
                gains.append(100.0 * (c["mean"] - t["mean"]) / abs(t["mean"]))
                wins += c["mean"] > t["mean"]
        if not used:
            continue
        pg = [100.0 * (paper.paper_cell("gym", d, "condt").mean - paper.paper_cell("gym", d, "dt").mean)
              / paper.paper_cell("gym", d, "dt").mean for d in used]
        pw = sum(g > 0 for g in pg)
        out.append(f"- ConDT ({f} preset): higher mean than DT on **{wins} of {len(used)}**, mean gain "
                   f"**{statistics.mean(gains):+.0f} %** ({', '.join(f'{g:+.0f} %' for g in gains)}); "
                   f"the paper on the same datasets: {pw} of {len(used)}, {statistics.mean(pg):+.0f} %.")
    verdicts = [v for f in presets for v in summary["presets"][f]["verdicts"]]
    for better, than in (("condt", "dt"),):
        counts: dict[str, int] = {}
        for v in verdicts:
            if v["better"] == better and v["than"] == than and v["budget"]["fidelity"] == "paper":
                counts[v["verdict"]] = counts.get(v["verdict"], 0) + 1
        if counts:
            out.append("- The claim \"ConDT > DT\" per dataset (paper preset): "
                       + ", ".join(f"{n} {k}" for k, n in sorted(counts.items())) + ".")
    out += ["", "**The probe, per cell** (mean over seeds of each reader's R², the first point → the "
            "last; pre: the state token before τ_t and the LayerNorm; post: as the GPT reads it):", "",
            "| Dataset | Variant | preset | seeds | pre, linear | pre, k-NN | post, linear "
            "| post, k-NN | flag |",
            "|---|---|---|---:|---|---|---|---|---|"]
    for d, v, f in sorted(probes, key=key):
        p = probes[(d, v, f)]
        flag = ((cell.get((d, v, f)) or {}).get("state_information") or {}).get("message") or ""
        out.append(f"| {d} | {VARIANT_LABELS[v]} | {f} | {p['seeds']} | "
                   + " | ".join(f"{p[r][0]:.2f} → {p[r][1]:.2f}" if r in p else "–" for r in PROBE_READERS)
                   + f" | {flag} |")
    out += ["", "**Wall time** (per sweep, from its runs' records):", ""]
    for s in summary["sweeps"]:
        t = s["timings"]
        out.append(f"- sweep {s['id']} ({s['fidelity']}): {t['runs']} runs, {t['submitted'][:16]} → "
                   f"{(t['last_end'] or '–')[:16]} UTC, {_num(t['wall_seconds'])} s, a run's median "
                   f"{_num(t['run_seconds_median'])} s")
    return "\n".join(out) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--url", default="http://127.0.0.1:8000")
    parser.add_argument("--sweep", type=int, action="append", required=True)
    parser.add_argument("--env", choices=ENVS, help="only this environment's datasets")
    parser.add_argument("--budget", metavar="STEPS/EPISODES",
                        help="the cells' main budget, e.g. 1000/10 (default: each cell's largest)")
    parser.add_argument("--out", type=Path, default=HERE)
    args = parser.parse_args()
    base = args.url.rstrip("/")
    sweeps = [get(base, f"/api/sweeps/{sid}") for sid in args.sweep]
    only = f"sweep_id={args.sweep[0]}&" if len(args.sweep) == 1 else ""
    args.out.mkdir(parents=True, exist_ok=True)
    from condt import paper, tables

    def query(preset: str) -> str:
        return only + f"preset={preset}" + (f"&budget={preset}/{args.budget}" if args.budget else "")

    def wanted(dataset: str) -> bool:
        return args.env is None or dataset.partition("-")[0] == args.env

    tag = args.env or "gym"
    presets = sorted({f for s in sweeps for f in s["fidelity"].split("+")})
    summary: dict = {"sweeps": [{"id": s["id"], "name": s["name"], "fidelity": s["fidelity"],
                                 "timings": timings(s)} for s in sweeps], "presets": {}}
    figures, normalized = [], {}
    datasets: set[str] = set()
    for preset in presets:
        table = get(base, f"/api/results/gym?{query(preset)}")
        rows = [r for r in table["rows"] if wanted(r["dataset"]) and r["n"]]
        keys = sorted({r["budget"]["main"] for r in rows if r.get("budget")})
        if len(keys) != 1:
            raise SystemExit(f"the {preset} runs have {len(keys)} budgets: {keys}; pick one with --budget")
        for score in ("return", "normalized") if args.env is None else ():  # the API's: all of Table 1
            md = get(base, f"/api/results/gym?{query(preset)}&score={score}&format=md", raw=True)
            (args.out / f"table1-{tag}-{preset}-{score}.md").write_text(md)
        norm_rows = get(base, f"/api/results/gym?{query(preset)}&score=normalized")["rows"]
        normalized[preset] = [r for r in norm_rows if wanted(r["dataset"])]
        datasets |= {r["dataset"] for r in rows}
        variants = {r["variant"] for r in rows}
        ds = sorted({r["dataset"] for r in rows}, key=dataset_order)
        claims = [paper.Claim("gym", d, "condt", than) for d in ds
                  for than in ("dt", "dt_rot", "dt_prod", "condt_wo_prod") if {"condt", than} <= variants]
        claims += [paper.Claim("gym", d, v, "dt") for d in ds for v in ("dt_prod", "condt_wo_prod")
                   if {v, "dt"} <= variants]
        summary["presets"][preset] = {
            "budget": keys[0], "rows": [{k: r.get(k) for k in ROW_KEYS} for r in rows],
            "verdicts": tables.verdicts(rows, claims=claims)}
    for preset in presets:
        figures += export_figures(base, query(preset), "#learning-curves", "", f"-{preset}-return",
                                  args.out, datasets)
    full = get(base, f"/api/results/gym?{only}" + (f"budget=paper/{args.budget}" if args.budget else ""))
    summary["preset_comparisons"] = [c for c in full.get("preset_comparisons") or [] if wanted(c["dataset"])]
    probe_query = (query("both") if len(presets) > 1 else query(presets[0]))
    if len(presets) > 1 and args.budget:  # the page takes one budget; the probe figures' own
        probe_query = only + "preset=both"
    figures += export_figures(base, probe_query, "#probe-curves", "probe-", "", args.out, datasets)
    summary["probe_curves"] = {
        p: [c for c in get(base, f"/api/figures/probe-curves?{query(p)}") if wanted(c["dataset"])]
        for p in presets}
    (args.out / f"summary-{tag}.json").write_text(json.dumps(summary, indent=1) + "\n")
    probes = probe_cells(base, sweeps, datasets, args.budget)
    (args.out / f"block-{tag}.md").write_text(block_markdown(summary, normalized, probes))
    print(json.dumps(summary["sweeps"], indent=1))
    for preset, block in summary["presets"].items():
        print(f"## {preset} ({block['budget']})")
        for v in block["verdicts"]:
            print(f"  - {v['text']}")
    for c in summary["preset_comparisons"]:
        print(f"paper vs reference {c['dataset']} {c['variant']}: {c['paper']['mean']:.1f} vs "
              f"{c['reference']['mean']:.1f}, diff {c['diff']:.1f} ± {c['diff_se']}, p = {c['p_value']}: "
              f"{c['verdict']}")
    print("figures:", ", ".join(figures))
    print(f"tables: {args.out / f'block-{tag}.md'}")


if __name__ == "__main__":
    main()
