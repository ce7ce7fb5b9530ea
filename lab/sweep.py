"""`condt sweep submit FILE` and `condt sweep status ID`: a small client of the REST API.

A sweep file is exactly the body of `POST /api/sweeps` (the repo's `sweeps/*.json` are examples).
`submit` asks the service for a dry run first and prints its estimate (runs, steps, wall time on
the connected cluster), then submits; with `--wait` it follows the sweep with a progress bar until
every run has ended. Ctrl-C stops the waiting, never the sweep. Exit codes: 0 submitted (with
`--wait`: every run succeeded, or was stopped early by its search), 1 some run failed or was
cancelled, 2 bad input or no service.

The estimate is read through the service's own model of it (`service.estimate.SweepEstimate`),
which is why this client is the top floor's: the core (`condt.cli`) imports no service code.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from condt.cli.http import ServiceError, request
from condt.settings import get_settings

if TYPE_CHECKING:
    from service.estimate.models import SweepEstimate

TERMINAL = ("succeeded", "failed", "cancelled")


def _err(msg: str) -> int:
    print(f"condt sweep: {msg}", file=sys.stderr)
    return 2


def read_sweep_file(path: str) -> dict[str, Any]:
    """The payload in `path`; ValueError saying what is wrong with the file."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{path}: no such file (the repo's sweep files are in sweeps/)")
    try:
        body = json.loads(p.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON: {exc}") from None
    if not isinstance(body, dict):
        raise ValueError(f"{path}: a sweep file holds one JSON object (the body of POST /api/sweeps), "
                         f"not a {type(body).__name__}")
    return body


def _duration(seconds: float | None) -> str:
    if seconds is None:
        return "unknown"
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def _measuring_line(est: SweepEstimate) -> str:
    """How far the service's measuring of this machine's step rates is."""
    left = est.measure_seconds_left
    return (f"measuring step rates: {est.kinds_measured}/{est.kinds} kinds measured, "
            f"{est.kinds_provisional} priced provisionally"
            + (f", about {_duration(left)} left" if left is not None else ""))


def describe_estimate(est: SweepEstimate) -> str:
    """The dry run's answer in a few lines."""
    lines = [f"{est.runs} runs ({est.runnable} can start), {est.total_steps:,} gradient steps, "
             f"{est.eval_episodes:,} evaluation episodes"]
    if est.wall_seconds is None:
        lines.append("wall time: not known yet - the service is measuring this machine's step rates "
                     "(once per machine and kind of run); ask again shortly")
    else:
        provisional = " (provisional)" if est.provisional else ""
        lines.append(f"estimated wall time{provisional}: {_duration(est.wall_seconds)} on {est.slots} "
                     f"parallel slot{'s' if est.slots != 1 else ''} "
                     f"({est.cpu_hours or 0.0:.1f} CPU-hours of training and evaluation)")
    if est.measuring:
        lines.append(_measuring_line(est))
    if est.queued_ahead:
        lines.append(f"{est.queued_ahead} runs of other sweeps are queued or running ahead of it")
    for problem in est.problems:
        lines.append(f"warning: {problem}")
    return "\n".join(lines)


def dry_run(base: str, payload: dict[str, Any], token: str | None) -> SweepEstimate:
    """The service's estimate of `payload` (`POST /api/sweeps?dry_run=true`), parsed with its model."""
    from service.estimate.models import SweepEstimate

    return SweepEstimate.model_validate(request(base, "POST", "/api/sweeps?dry_run=true", payload, token))


def wait_for_estimate(base: str, payload: dict[str, Any], token: str | None, poll_s: float = 2.0,
                      timeout_s: float = 900.0, progress: bool = True) -> SweepEstimate:
    """Ask for the dry run until it has a wall time for every run (measured, or provisional for
    the kinds not measured yet); a progress bar over the kinds measured on stderr meanwhile."""
    from tqdm import tqdm

    est = dry_run(base, payload, token)
    if est.wall_seconds is not None or not est.measuring:
        return est
    deadline = time.monotonic() + timeout_s
    bar = tqdm(total=est.kinds, desc="measuring step rates", unit="kind",
               disable=not progress, dynamic_ncols=True,
               bar_format="{l_bar}{bar}| {n}/{total} kinds [{elapsed}]{postfix}")
    try:
        while est.measuring and est.wall_seconds is None and time.monotonic() < deadline:
            bar.n = est.kinds_measured
            left = est.measure_seconds_left
            bar.set_postfix_str("" if left is None else f"about {_duration(left)} left")
            bar.refresh()
            time.sleep(poll_s)
            est = dry_run(base, payload, token)
    finally:
        bar.close()
    return est


def _status_line(detail: dict[str, Any]) -> str:
    counts = ", ".join(f"{n} {k}" for k, n in detail["counts"].items() if n)
    return f"sweep {detail['id']} {detail['status']} {100 * detail['progress']:.0f}% ({counts})"


def _planned(detail: dict[str, Any]) -> int:
    return int(detail.get("planned_runs") or detail["n_runs"])


def wait_for(base: str, sweep_id: int, poll_s: float = 5.0, progress: bool = True) -> dict[str, Any]:
    """Follow the sweep until every run has ended; a progress bar over its runs on stderr."""
    from tqdm import tqdm

    detail = request(base, "GET", f"/api/sweeps/{sweep_id}")
    bar = tqdm(total=_planned(detail), desc=f"sweep {sweep_id}", unit="run", disable=not progress,
               dynamic_ncols=True,
               bar_format="{l_bar}{bar}| {n:.1f}/{total} runs [{elapsed}<{remaining}]{postfix}")
    try:
        while True:
            bar.total = _planned(detail)  # an Optuna search adds runs as it goes
            bar.n = round(detail["progress"] * bar.total, 2)
            bar.set_postfix_str(", ".join(f"{n} {k}" for k, n in detail["counts"].items() if n))
            bar.refresh()
            if detail["status"] in TERMINAL:
                return detail
            time.sleep(poll_s)
            try:
                detail = request(base, "GET", f"/api/sweeps/{sweep_id}")
            except ServiceError as exc:  # a restarting controller: keep waiting
                bar.write(f"condt sweep: {exc}; retrying")
    finally:
        bar.close()


def _outcome(detail: dict[str, Any], base: str) -> int:
    print(_status_line(detail))
    for run in detail.get("runs", []):
        if run["status"] in ("failed", "cancelled"):
            print(f"  run {run['id']} {run['variant']} {run['dataset']} seed {run['seed']}: "
                  f"{run['status']}{': ' + run['error'] if run['error'] else ''}")
    if detail.get("search"):
        print(f"search results: {base}/sweeps/{detail['id']} (ranked configurations), "
              f"{base}/api/sweeps/{detail['id']}/search")
    else:
        print(f"results: {base}/results/{{gym,atari,adroit}}?sweep_id={detail['id']}")
    return 0 if detail["status"] == "succeeded" else 1


def cmd_submit(args: argparse.Namespace) -> int:
    try:
        payload = read_sweep_file(args.file)
    except ValueError as exc:
        return _err(str(exc))
    base, token = args.url, args.token
    try:
        est = wait_for_estimate(base, payload, token, progress=not args.quiet)
        print(describe_estimate(est), flush=True)
        if args.dry_run:
            return 0
        if not args.yes and sys.stdin.isatty():
            if input("submit it? [y/N] ").strip().lower() not in ("y", "yes"):
                print("not submitted")
                return 0
        created = request(base, "POST", "/api/sweeps", payload, token)
        print(f"submitted sweep {created['id']} ({created['name']}): {len(created['runs'])} runs\n"
              f"  {base}/sweeps/{created['id']}", flush=True)
        if not args.wait:
            return 0
        try:
            detail = wait_for(base, created["id"], progress=not args.quiet)
        except KeyboardInterrupt:
            print(f"\nstopped waiting; the sweep goes on (condt sweep status {created['id']})")
            return 0
        return _outcome(detail, base)
    except ServiceError as exc:
        return _err(str(exc))


def cmd_status(args: argparse.Namespace) -> int:
    base = args.url
    try:
        detail = request(base, "GET", f"/api/sweeps/{args.id}")
        if args.wait and detail["status"] not in TERMINAL:
            detail = wait_for(base, args.id, progress=not args.quiet)
    except ServiceError as exc:
        return _err(str(exc))
    except KeyboardInterrupt:
        return 0
    if args.json:
        print(json.dumps(detail, indent=2))
        return 0 if detail["status"] == "succeeded" else 1
    print(f"{detail['name']}  ({detail['fidelity']} presets)")
    print(f"{'run':>6} {'variant':<14} {'dataset':<26} {'seed':>4} {'status':<10} {'progress':>8}  error")
    for run in detail["runs"]:
        print(f"{run['id']:>6} {run['variant']:<14} {run['dataset']:<26} {run['seed']:>4} "
              f"{run['status']:<10} {100 * run['progress']:>7.0f}%  {(run['error'] or '')[:60]}")
    return _outcome(detail, base)


def add_sweep_commands(subparsers: Any) -> None:
    """Register ``sweep submit|status`` on the main CLI's subparsers."""
    sweep = subparsers.add_parser("sweep", help="submit a sweep file to a running service, follow it")
    sub = sweep.add_subparsers(dest="sweep_command", required=True)
    settings = get_settings()
    url = settings.url

    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("--url", default=url, help="the service (default: $CONDT_URL or %(default)s)")
        p.add_argument("--quiet", action="store_true", help="no progress bar while waiting")

    p = sub.add_parser("submit", help="estimate, then submit a sweep file (the body of POST /api/sweeps)")
    p.add_argument("file", metavar="FILE", help="e.g. sweeps/table1-hopper-short.json")
    common(p)
    p.add_argument("--token", default=settings.api_token,
                   help="the service's CONDT_API_TOKEN (default: that variable)")
    p.add_argument("--wait", action="store_true", help="follow the sweep until every run has ended")
    p.add_argument("--yes", action="store_true", help="do not ask before submitting")
    p.add_argument("--dry-run", action="store_true", help="print the estimate only")
    p.set_defaults(func=cmd_submit)

    p = sub.add_parser("status", help="a sweep's runs and their state")
    p.add_argument("id", type=int, metavar="ID")
    common(p)
    p.add_argument("--wait", action="store_true", help="follow it until every run has ended")
    p.add_argument("--json", action="store_true", help="the API's sweep object")
    p.set_defaults(func=cmd_status)
