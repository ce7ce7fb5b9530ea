"""A trial's start through the real service: what each run of a sweep paid before its training
loop (`time/start_seconds`), for each slot's first run (a new runner process) and for the later
ones (a runner that ran a trial before), against a peer source tree measured in the same run.

Starts `condt serve` (embedded Ray, its own `$CONDT_HOME` under a temporary folder whose
`datasets/` is a link to the data home given, so nothing is generated), submits the sweep, waits
for it to end and reads each run's start, its wait for a slot and its place among its process's
trials from `GET /api/runs/{id}`. Then the same for `--against` (another commit's source tree,
e.g. `git worktree add /tmp/before <commit>`, run by its own `--python`), in a fresh home too.

    CONDT_HOME=... .venv/bin/python benchmarks/trial_start.py                      # this tree only
    CONDT_HOME=... .venv/bin/python benchmarks/trial_start.py --against /tmp/before \\
        --python /tmp/before/.venv/bin/python

The data home must hold the sweep's datasets (`condt data generate hopper-medium` for the
default sweep, `sweeps/hopper-estimate-check.json`: 10 short runs on 2 slots). Run it with
nothing else on the machine, or say what ran beside the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

from common import cpu_header
from service_load import _get, start_server, stop_server

ROOT = Path(__file__).resolve().parent.parent
TERMINAL = {"succeeded", "failed", "cancelled", "stopped"}


def run_sweep(data_home: Path, body: dict, source: Path | None, python: str | None,
              timeout_s: float) -> list[dict]:
    """Each run's start seconds, queued seconds, process_trial and status, in run order."""
    with tempfile.TemporaryDirectory(prefix="condt-trial-start-") as tmp:
        home = Path(tmp)
        (home / "datasets").symlink_to((data_home / "datasets").resolve())
        proc, url = start_server(home, busy=True, source=source, python=python)
        try:
            sweep = _get(f"{url}/api/sweeps", body)
            deadline = time.monotonic() + timeout_s
            while True:
                detail = _get(f"{url}/api/sweeps/{sweep['id']}")
                runs = detail["runs"]
                done = sum(r["status"] in TERMINAL for r in runs)
                print(f"\r  {done}/{len(runs)} runs ended", end="", file=sys.stderr, flush=True)
                if done == len(runs):
                    break
                if time.monotonic() > deadline:
                    raise SystemExit(f"the sweep did not end in {timeout_s:.0f} s; see {home / 'server.log'}")
                time.sleep(2)
            print(file=sys.stderr)
            rows = []
            for r in runs:
                full = _get(f"{url}/api/runs/{r['id']}")
                metrics = full.get("latest_metrics") or {}
                worker = full.get("worker") or {}
                rows.append({"id": r["id"], "status": full["status"],
                             "start": metrics.get("time/start_seconds"),
                             "queued": metrics.get("time/queued_seconds"),
                             "process_trial": worker.get("process_trial"),
                             "pid": worker.get("pid")})
            return rows
        finally:
            stop_server(proc)


def _median(xs: list[float]) -> float | None:
    return statistics.median(xs) if xs else None


def summary(rows: list[dict], slots: int) -> dict:
    """Median start of all runs, of each slot's first (by run order) and of the later ones.

    A tree that records `process_trial` is split by it; one that does not (a peer from before the
    runners) by order: the first `slots` runs started a new process each, as did the rest there."""
    starts = [r for r in rows if r["start"] is not None]
    if any(r["process_trial"] is not None for r in starts):
        first = [r["start"] for r in starts if (r["process_trial"] or 1) == 1]
        later = [r["start"] for r in starts if (r["process_trial"] or 1) > 1]
    else:
        first = [r["start"] for r in starts[:slots]]
        later = [r["start"] for r in starts[slots:]]
    return {"runs": len(rows), "succeeded": sum(r["status"] == "succeeded" for r in rows),
            "processes": len({r["pid"] for r in rows if r["pid"] is not None}),
            "median_all": _median([r["start"] for r in starts]), "median_first": _median(first),
            "median_later": _median(later), "first": first, "later": later}


def _fmt(x: float | None) -> str:
    return "–" if x is None else f"{x:.2f} s"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sweep", type=Path, default=ROOT / "sweeps" / "hopper-estimate-check.json")
    parser.add_argument("--data-home", type=Path, default=None,
                        help="a CONDT_HOME holding the sweep's datasets (default: $CONDT_HOME)")
    parser.add_argument("--against", type=Path, default=None, help="a peer source tree")
    parser.add_argument("--python", default=None, help="the peer's interpreter")
    parser.add_argument("--slots", type=int, default=os.cpu_count() or 1,
                        help="the embedded Ray's parallel runs (its CPUs at 1 per run)")
    parser.add_argument("--timeout", type=float, default=1800.0)
    parser.add_argument("--json", type=Path, default=None, help="write every run's row here too")
    args = parser.parse_args(argv)
    data_home = args.data_home or (Path(os.environ["CONDT_HOME"]) if os.environ.get("CONDT_HOME") else None)
    if data_home is None or not (data_home / "datasets").is_dir():
        parser.error("give --data-home (or CONDT_HOME): a data home whose datasets/ holds the sweep's data")
    body = json.loads(args.sweep.read_text())
    print(cpu_header())
    print(f"sweep: {args.sweep.name} ({body.get('name', '')}), data from {data_home}")
    trees = {"this tree": (None, None)}
    if args.against is not None:
        trees["peer " + str(args.against)] = (args.against, args.python)
    results = {}
    for label, (source, python) in trees.items():
        print(f"{label}:", file=sys.stderr)
        rows = run_sweep(data_home, body, source, python, args.timeout)
        results[label] = {"rows": rows, **summary(rows, args.slots)}
    print(f"\n{'tree':<40} {'runs':>5} {'ok':>4} {'procs':>6} {'median':>9} {'first':>9} {'later':>9}")
    for label, r in results.items():
        print(f"{label:<40} {r['runs']:>5} {r['succeeded']:>4} {r['processes']:>6} "
              f"{_fmt(r['median_all']):>9} {_fmt(r['median_first']):>9} {_fmt(r['median_later']):>9}")
        print(f"  later runs' starts: {', '.join(f'{x:.1f}' for x in sorted(r['later']))}")
    if len(results) == 2:
        mine, peer = results.values()
        if mine["median_later"] and peer["median_later"]:
            print(f"later runs' median start, this tree / peer: "
                  f"{mine['median_later'] / peer['median_later']:.2f}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
