"""The numbers and figures of docs/reproduction.md, read from a running service.

    .venv/bin/python docs/reproduction/report.py --sweep 2 [--url http://127.0.0.1:8000]

Writes into docs/reproduction/: the sweep's Table 1 as the API exports it (Markdown, raw and
normalised), its verdicts and timings as JSON, and the results page's learning-curve figures as
PNGs, exported by plotly itself (`Plotly.toImage`) in headless Debian chromium from the same page
a user sees. Prints a summary to paste into the document.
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


def get(base: str, path: str, raw: bool = False):
    with urllib.request.urlopen(base + path, timeout=60) as resp:
        body = resp.read()
    return body.decode() if raw else json.loads(body)


def _t(iso: str) -> datetime:
    return datetime.fromisoformat(iso)


def timings(sweep: dict) -> dict:
    runs = sweep["runs"]
    start = min(_t(r["started_at"]) for r in runs if r["started_at"])
    end = max(_t(r["finished_at"]) for r in runs if r["finished_at"])
    per_run = [(_t(r["finished_at"]) - _t(r["started_at"])).total_seconds() for r in runs
               if r["started_at"] and r["finished_at"]]
    return {"submitted": sweep["created_at"], "first_start": start.isoformat(), "last_end": end.isoformat(),
            "wall_seconds": round((end - _t(sweep["created_at"])).total_seconds(), 1),
            "run_seconds_median": round(statistics.median(per_run), 1),
            "run_seconds_sum": round(sum(per_run), 1), "runs": len(runs),
            "statuses": sweep["counts"]}


def export_figures(base: str, budget: str, out: Path) -> list[str]:
    from playwright.sync_api import sync_playwright

    written = []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        for score in ("return", "normalized"):
            page.goto(f"{base}/results/gym?score={score}&budget={budget}")
            page.wait_for_selector("#learning-curves [data-figure] svg.main-svg")
            ids = page.eval_on_selector_all("#learning-curves [data-figure]", "els => els.map(e => e.id)")
            for fig_id in ids:
                if not fig_id.startswith("fig-curve-hopper"):
                    continue
                url = page.evaluate("id => Plotly.toImage(document.getElementById(id), "
                                    "{format: 'png', width: 900, height: 440, scale: 1})", fig_id)
                name = f"{fig_id.removeprefix('fig-curve-')}-{score}.png"
                (out / name).write_bytes(base64.b64decode(url.split(",", 1)[1]))
                written.append(name)
        browser.close()
    return written


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--url", default="http://127.0.0.1:8000")
    parser.add_argument("--sweep", type=int, required=True)
    parser.add_argument("--out", type=Path, default=HERE)
    args = parser.parse_args()
    base, sid = args.url.rstrip("/"), args.sweep
    sweep = get(base, f"/api/sweeps/{sid}")
    table = get(base, f"/api/results/gym?sweep_id={sid}")
    keys = sorted({r["budget"]["main"] for r in table["rows"] if r.get("budget")})
    if len(keys) != 1:
        raise SystemExit(f"sweep {sid} has runs of {len(keys)} budgets: {keys}")
    budget = keys[0]
    args.out.mkdir(parents=True, exist_ok=True)
    for score in ("return", "normalized"):
        md = get(base, f"/api/results/gym?sweep_id={sid}&score={score}&format=md", raw=True)
        (args.out / f"table1-hopper-{score}.md").write_text(md)
    # the paper's claims (ConDT > DT), and ConDT against each ablation, by the same one-sided
    # Welch test the dashboard uses
    from condt import paper, tables

    hopper = [r for r in table["rows"] if r["dataset"].startswith("hopper") and r["n"]]
    claims = [paper.Claim("gym", d, "condt", than) for d in sorted({r["dataset"] for r in hopper})
              for than in ("dt", "dt_rot", "dt_prod", "condt_wo_prod")]
    claims += [paper.Claim("gym", d, "dt_prod", "dt") for d in sorted({r["dataset"] for r in hopper})]
    verdicts = tables.verdicts(hopper, claims=claims)
    summary = {"sweep": sid, "name": sweep["name"], "budget": budget, "timings": timings(sweep),
               "rows": [{k: r[k] for k in ("dataset", "variant", "mean", "se", "n", "p_vs_dt",
                                            "paper_mean", "paper_se")}
                        for r in table["rows"] if r["dataset"].startswith("hopper") and r["n"]],
               "verdicts": verdicts}
    (args.out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    figures = export_figures(base, budget, args.out)
    print(json.dumps({k: summary[k] for k in ("sweep", "budget", "timings")}, indent=1))
    for v in verdicts:
        print(f"- {v['text']}")
    print("figures:", ", ".join(figures))


if __name__ == "__main__":
    main()
