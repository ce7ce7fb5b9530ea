"""The numbers and figures of docs/reproduction.md, read from a running service.

    .venv/bin/python docs/reproduction/report.py --sweep 1 --sweep 2 --out docs/reproduction/3pct \
        [--url http://127.0.0.1:8000]

Reads the sweeps' runs through the API (one sweep: `sweep_id`; several: every finished run of
the service, which must then hold only those sweeps' runs) and writes into `--out`: Table 1 as
the API exports it (Markdown, raw and normalised; one file per preset the runs have), the
paper-vs-reference comparison, the claims' verdicts, the state-information probe per cell and
the timings as JSON, and the results page's learning-curve and probe figures as PNGs, exported by
plotly itself (`Plotly.toImage`) in headless Debian chromium from the page a user sees. Prints
a summary to paste into the document.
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


def export_figures(base: str, query: str, section: str, prefix: str, suffix: str, out: Path) -> list[str]:
    """Every figure of one section of the results page (`#learning-curves`, `#probe-curves`)."""
    from playwright.sync_api import sync_playwright

    written = []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        page.goto(f"{base}/results/gym?{query}")
        page.wait_for_selector(f"{section} [data-figure] svg.main-svg")
        ids = page.eval_on_selector_all(f"{section} [data-figure]", "els => els.map(e => e.id)")
        for fig_id in ids:
            if "hopper" not in fig_id:
                continue
            url = page.evaluate("id => Plotly.toImage(document.getElementById(id), "
                                "{format: 'png', width: 900, height: 440, scale: 1})", fig_id)
            name = f"{prefix}{fig_id.removeprefix('fig-curve-').removeprefix('fig-probe-')}{suffix}.png"
            (out / name).write_bytes(base64.b64decode(url.split(",", 1)[1]))
            written.append(name)
        browser.close()
    return written


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--url", default="http://127.0.0.1:8000")
    parser.add_argument("--sweep", type=int, action="append", required=True)
    parser.add_argument("--out", type=Path, default=HERE)
    args = parser.parse_args()
    base = args.url.rstrip("/")
    sweeps = [get(base, f"/api/sweeps/{sid}") for sid in args.sweep]
    only = f"sweep_id={args.sweep[0]}&" if len(args.sweep) == 1 else ""
    args.out.mkdir(parents=True, exist_ok=True)
    from condt import paper, tables

    presets = sorted({f for s in sweeps for f in s["fidelity"].split("+")})
    summary: dict = {"sweeps": [{"id": s["id"], "name": s["name"], "fidelity": s["fidelity"],
                                 "timings": timings(s)} for s in sweeps], "presets": {}}
    figures = []
    for preset in presets:
        table = get(base, f"/api/results/gym?{only}preset={preset}")
        keys = sorted({r["budget"]["main"] for r in table["rows"] if r.get("budget")})
        if len(keys) != 1:
            raise SystemExit(f"the {preset} runs have {len(keys)} budgets: {keys}")
        for score in ("return", "normalized"):
            md = get(base, f"/api/results/gym?{only}preset={preset}&score={score}&format=md", raw=True)
            (args.out / f"table1-hopper-{preset}-{score}.md").write_text(md)
        rows = [r for r in table["rows"] if r["dataset"].startswith("hopper") and r["n"]]
        datasets = sorted({r["dataset"] for r in rows})
        variants = {r["variant"] for r in rows}
        claims = [paper.Claim("gym", d, "condt", than) for d in datasets
                  for than in ("dt", "dt_rot", "dt_prod", "condt_wo_prod") if {"condt", than} <= variants]
        claims += [paper.Claim("gym", d, v, "dt") for d in datasets for v in ("dt_prod", "condt_wo_prod")
                   if {v, "dt"} <= variants]
        summary["presets"][preset] = {
            "budget": keys[0], "rows": [{k: r.get(k) for k in ROW_KEYS} for r in rows],
            "verdicts": tables.verdicts(rows, claims=claims)}
        figures += export_figures(base, f"{only}preset={preset}", "#learning-curves", "", f"-{preset}-return",
                                  args.out)
    full = get(base, f"/api/results/gym?{only}")
    summary["preset_comparisons"] = full.get("preset_comparisons") or []
    if len(presets) > 1:
        figures += export_figures(base, f"{only}preset=both", "#probe-curves", "probe-", "", args.out)
    else:
        figures += export_figures(base, f"{only}preset={presets[0]}", "#probe-curves", "probe-", "", args.out)
    summary["probe_curves"] = {p: get(base, f"/api/figures/probe-curves?{only}preset={p}") for p in presets}
    (args.out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    print(json.dumps(summary["sweeps"], indent=1))
    for preset, block in summary["presets"].items():
        print(f"## {preset} ({block['budget']})")
        for r in block["rows"]:
            si = r["state_information"] or {}
            print(f"  {r['variant']:14s} {r['mean']:8.1f} ± {r['se'] or 0:6.1f} (n={r['n']}) "
                  f"p vs DT {r['p_vs_dt']}; state R² {si.get('initial')} -> {si.get('after_pretrain')} "
                  f"-> {si.get('last')} {si.get('message') or ''}")
        for v in block["verdicts"]:
            print(f"  - {v['text']}")
    for c in summary["preset_comparisons"]:
        print(f"paper vs reference {c['variant']}: {c['paper']['mean']:.1f} vs {c['reference']['mean']:.1f}, "
              f"diff {c['diff']:.1f} ± {c['diff_se']}, p = {c['p_value']}: {c['verdict']}")
    print("figures:", ", ".join(figures))


if __name__ == "__main__":
    main()
